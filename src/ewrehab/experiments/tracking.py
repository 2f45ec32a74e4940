"""Trajectory tracking (paper section 3.3, Figs 10-11, Table 2) on the MuJoCo plant with its
hardware imperfections (:func:`~ewrehab.plant.dynamics.realistic_params`).

Every controller is tuned by IPSO on a training scenario under the same physical bounds
(:mod:`ewrehab.control.limits`: stiffness, damping and integral ceilings per joint from the
loop's dead time; the plant's torque and torque-rate limits) and the same cost, with a budget
proportional to its number of gains, from several tuner seeds; then all are evaluated on other
scenarios and seeds:

- training: a minimum-jerk sequence with a disturbance (seed 10000 + seed);
- Fig 10: pulse, triangular and sinusoidal references, no disturbance;
- Fig 11 / Table 2: other minimum-jerk sequences with other disturbances and sensor noise
  (seeds seed+1 .. seed+n), reported as mean and SD over the seeds.

The patient's arm is attached through the cuff and passive (no muscle torque). The loop is the
robot's :class:`~ewrehab.control.loop.CompliantLoop` with a prescribed trajectory as its
reference source. Cost (:func:`tracking_cost`): each joint's mean absolute error as a fraction
of its range, plus ``rate_weight`` times each joint's RMS torque rate as a fraction of
``tau_max / 10 ms``, summed over joints.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy import signal

from ..control.controllers import DESMC, DESMCBL, PD
from ..control.fuzzy_pid import AFPID
from ..control.ipso import IPSO
from ..control.limits import LoopLimits, loop_limits
from ..control.loop import CompliantLoop, TrajectorySource
from ..plant.dynamics import PlantParams, realistic_params
from ..plant.mujoco_arm import SimulatedArm
from ..plant.twin import make_plant
from ..control.types import JOINTS
from ..fusion.chain import ChainConfig, robot_chain
from .session import SessionLog, SubjectStep, run_session
from .trajectories import minimum_jerk_sequence, reference_signal

CONTROLLERS = {"PD": PD, "AF-PID": AFPID, "DE-SMC": DESMC, "DE-SMC-BL": DESMCBL}
PAPER_TABLE2 = {
    "PD": {"max": (2.56, 1.79, 0.91), "mean": (0.52, 0.47, 0.18)},
    "AF-PID": {"max": (1.91, 1.43, 0.77), "mean": (0.41, 0.23, 0.13)},
    "DE-SMC": {"max": (0.74, 0.66, 0.25), "mean": (0.15, 0.14, 0.08)},
}
#: The paper's row each of our controllers is compared with.
PAPER_ROW = {"PD": "PD", "AF-PID": "AF-PID", "DE-SMC": "DE-SMC", "DE-SMC-BL": "DE-SMC"}
AMPLITUDE_RAD = np.radians([15.0, 8.0, 20.0])
RANGE_LO = np.radians([-85.0, -12.0, -30.0])
RANGE_HI = np.radians([-40.0, 12.0, 30.0])
Q0 = np.radians([-62.5, 0.0, 0.0])
DIST_NM = np.array([0.8, 0.15, 0.05])


def disturbance(n: int, fs_hz: float, seed: int, amplitude_nm: np.ndarray = DIST_NM) -> np.ndarray:
    """External torque on the robot (n, 3) N*m: three random sinusoids (0.2-3 Hz) and a low-passed noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / fs_hz
    out = np.zeros((n, 3))
    for j in range(3):
        for _ in range(3):
            out[:, j] += np.sin(2 * np.pi * rng.uniform(0.2, 3.0) * t + rng.uniform(0, 2 * np.pi)) / 3
        a = np.exp(-2 * np.pi * 5.0 / fs_hz)  # first-order low-pass at 5 Hz
        lp = signal.lfilter([1 - a], [1, -a], rng.standard_normal(n))
        out[:, j] += lp / (np.std(lp) + 1e-12) * 0.3
    return out * amplitude_nm


@dataclass(frozen=True)
class Scenario:
    """A reference (n, 3) with optional disturbance (n, 3)."""

    name: str
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    dist: np.ndarray | None = None


TRAIN_SEED_OFFSET = 10_000  # the training scenario's seed never equals an evaluation seed


def make_scenarios(fs_hz: float, duration_s: float, seeds: tuple[int, ...], train_seed: int = 0) -> dict[str, list[Scenario]]:
    """Training (seed ``TRAIN_SEED_OFFSET + train_seed``), Fig 10 and Fig 11 (``seeds``) scenarios."""
    n = int(round(duration_s * fs_hz))
    ts = TRAIN_SEED_OFFSET + train_seed
    train_ref = minimum_jerk_sequence(duration_s, fs_hz, Q0, RANGE_LO, RANGE_HI, seed=ts)
    out = {"train": [Scenario(f"train minimum-jerk seed {ts}", *train_ref, disturbance(n, fs_hz, ts))],
           "fig10": [Scenario(k, *reference_signal(k, duration_s, fs_hz, Q0, AMPLITUDE_RAD)) for k in ("pulse", "triangle", "sine")],
           "fig11": []}
    for s in seeds:
        ref = minimum_jerk_sequence(duration_s, fs_hz, Q0, RANGE_LO, RANGE_HI, seed=s)
        out["fig11"].append(Scenario(f"human-like seed {s}", *ref, disturbance(n, fs_hz, s)))
    return out


RATE_REF_S = 0.01  # torque-rate normaliser: the full torque limit in 10 ms
MODEL_ERROR = 0.2  # lumped model error of the controllers' nominal model


def simulate_tracking(controller, scenario: Scenario, plant: SimulatedArm, subject: SubjectStep | None = None) -> SessionLog:
    """One closed-loop run of ``controller`` on ``scenario``; ``subject`` (a closed-loop subject's
    step) puts its muscle torques on the arm, else the arm is passive."""
    chain = robot_chain(ChainConfig(fs_hz=1.0 / plant.dt), plant.params.geometry)
    loop = CompliantLoop(chain, TrajectorySource(scenario.q, scenario.qd, scenario.qdd), controller, joint_channels={})
    return run_session(loop, plant, len(scenario.q), scenario.q[0], subject=subject, disturbance=scenario.dist)


def torque_rate(log: SessionLog) -> np.ndarray:
    """Per-joint RMS rate of the applied torque, N*m/s."""
    dt = float(log.t[1] - log.t[0]) if len(log.t) > 1 else 1.0
    return np.sqrt(np.mean((np.diff(log.tau_motor, axis=0) / dt) ** 2, axis=0))


def hf_power_fraction(log: SessionLog, f_hz: float = 100.0) -> np.ndarray:
    """Per-joint share of the applied torque's power (mean removed) above ``f_hz``."""
    dt = float(log.t[1] - log.t[0])
    f, pxx = signal.periodogram(log.tau_motor, fs=1.0 / dt, axis=0, detrend="constant")
    tot = pxx.sum(axis=0)
    return np.where(tot > 0, pxx[f > f_hz].sum(axis=0) / np.where(tot > 0, tot, 1.0), 0.0)


def tracking_cost(log: SessionLog, tau_max: np.ndarray, rate_weight: float) -> float:
    """sum_j mean|e_j| / range_j + rate_weight * sum_j rms(dtau_j/dt) / (tau_max_j / 10 ms); inf if diverged."""
    err = log.q_ref - log.q
    if not (np.all(np.isfinite(err)) and np.all(np.isfinite(log.tau_motor))):
        return float("inf")
    e = np.mean(np.abs(err), axis=0) / (RANGE_HI - RANGE_LO)
    r = torque_rate(log) / (np.asarray(tau_max) / RATE_REF_S)
    return float(np.sum(e) + rate_weight * np.sum(r))


#: Cost of a gain vector outside the loop limits: this plus its violation, without a run. Every
#: run within the limits costs less, so a feasible point always beats an infeasible one, and
#: among infeasible points the smaller violation wins (Deb's feasibility rules, 2000).
INFEASIBLE_COST = 100.0


class TrackingCost:
    """Picklable cost of a gain vector for one controller class (for a process pool's map):
    :data:`INFEASIBLE_COST` + violation outside the loop limits, ``inf`` when the run diverges."""

    def __init__(self, cls, model, scenario: Scenario, params: PlantParams, limits: LoopLimits,
                 rate_weight: float, fixed: dict, seed: int, plant_kind: str = "mujoco") -> None:
        self.cls, self.model, self.scenario, self.params = cls, model, scenario, params
        self.limits, self.rate_weight, self.fixed, self.seed = limits, rate_weight, fixed, seed
        self.plant_kind = plant_kind
        self._plant: SimulatedArm | None = None

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_plant": None}

    def controller(self, v: np.ndarray):
        return self.cls.from_vector(v, model=self.model, **self.fixed)

    def __call__(self, v: np.ndarray) -> float:
        ctl = self.controller(v)
        excess = ctl.violation(self.limits)
        if excess > 1e-9:
            return INFEASIBLE_COST + excess
        if self._plant is None:
            self._plant = make_plant(self.params, self.seed, self.plant_kind)
        try:
            log = simulate_tracking(ctl, self.scenario, self._plant)
        except FloatingPointError:
            return float("inf")
        return tracking_cost(log, self.limits.tau_max, self.rate_weight)


@dataclass
class TunedController:
    """One IPSO run: best gains and cost, best cost after each generation against evaluations."""

    name: str
    tuner_seed: int
    gains: np.ndarray
    names: list[str]
    cost: float
    history: list[float]
    evals: list[int]


@dataclass
class Tuning:
    """Controllers tuned under the same limits and cost on the training scenario; ``controllers``
    holds, per name, the best of the repeated tunings."""

    budgets: dict[str, int]
    rate_weight: float
    limits: LoopLimits
    tuned: list[TunedController]
    controllers: dict
    model: object
    plant_params: PlantParams
    plant_kind: str = "mujoco"

    def spread(self, name: str) -> float:
        """(worst - best) / best final cost over the repeated tunings of ``name``."""
        c = [t.cost for t in self.tuned if t.name == name]
        return float((max(c) - min(c)) / min(c))


def fixed_params(name: str, params: PlantParams) -> dict:
    """Non-tuned parameters: AF-PID's anti-windup at the plant's torque limit."""
    return {"tau_limit_nm": params.torque_limit_nm} if name == "AF-PID" else {}


def budget_for(n_gains: int, evals_per_gain: int) -> tuple[int, int]:
    """(particles, iterations) of an IPSO budget of about ``evals_per_gain`` evaluations per gain:
    max(8, n_gains) particles (at most 24), iterations to fill the budget."""
    n_part = min(24, max(8, n_gains))
    return n_part, max(1, int(math.ceil(evals_per_gain * n_gains / n_part)) - 1)


def tune_controllers(seed: int = 0, quick: bool = False, evals_per_gain: int = 40, tuner_seeds: int = 2,
                     rate_weight: float = 0.1, plant_params: PlantParams | None = None,
                     names: tuple[str, ...] | None = None, map_fn=None,
                     progress: Callable[[str], None] | None = None,
                     advance: Callable[[float], None] | None = None, plant_kind: str = "mujoco") -> Tuning:
    """Tune every controller (``names``, default all of :data:`CONTROLLERS`) under the same limits
    and cost, ``tuner_seeds`` times from different tuner seeds; budgets ~ ``evals_per_gain`` x gains.
    ``map_fn`` evaluates a swarm (e.g. a process pool's ``map``); ``advance(fraction)`` is called
    after every generation with the fraction of all runs it completed. ``plant_kind`` "mujoco"
    (default) or "twin" is the plant the costs run on."""
    if quick:
        evals_per_gain, tuner_seeds = 2, 1
    params = plant_params or realistic_params()
    plant = make_plant(params, seed, plant_kind)
    train = make_scenarios(1.0 / plant.dt, 1.0 if quick else 2.0, seeds=(), train_seed=seed)["train"][0]
    model = plant.nominal_model(MODEL_ERROR, seed=seed, mode="lumped", q_ref=Q0)
    limits = loop_limits(params, model, Q0)
    tuned, controllers, budgets = [], {}, {}
    names = names or tuple(CONTROLLERS)
    total = tuner_seeds * sum(np.prod(budget_for(len(CONTROLLERS[n].tuning_bounds(limits)), evals_per_gain)
                                      + np.array([0, 1])) for n in names)
    base_map = map_fn or (lambda f, xs: [f(x) for x in xs])

    def mapper(f, xs):
        r = [v.result() if hasattr(v, "result") else v for v in base_map(f, xs)]
        if advance:
            advance(len(xs) / total)
        return r

    for name in names:
        cls = CONTROLLERS[name]
        fixed = fixed_params(name, params)
        cost = TrackingCost(cls, model, train, params, limits, rate_weight, fixed, seed, plant_kind)
        bounds = cls.tuning_bounds(limits)
        x0 = np.clip(cls(model=model, params=cls.Params(**fixed)).get_gains(), [b[0] for b in bounds],
                     [b[1] for b in bounds])
        n_part, n_iter = budget_for(len(bounds), evals_per_gain)
        best = None
        for k in range(tuner_seeds):
            tuner = IPSO(n_particles=n_part, n_iter=n_iter, seed=1000 * seed + k, map_fn=mapper)
            res = tuner.minimize(cost, bounds, x0=x0 if cost.controller(x0).within(limits) else None, log_scale=[True] * len(bounds))
            t = TunedController(name, 1000 * seed + k, res.x, [n for n, _, _ in cls.tunable()], res.fun,
                                list(res.history), [n_part * (i + 1) for i in range(n_iter + 1)])
            tuned.append(t)
            if best is None or t.cost < best.cost:
                best = t
            if progress:
                progress(f"tuned {name} (tuner seed {t.tuner_seed}, {tuner.budget} runs): cost {t.cost:.4g}")
        budgets[name] = n_part * (n_iter + 1)
        controllers[name] = cost.controller(best.gains)
    return Tuning(budgets, rate_weight, limits, tuned, controllers, model, params, plant_kind)


@dataclass
class TrackingResult:
    tuning: Tuning
    table2: list[dict]
    fig10: list[dict]
    seeds: tuple[int, ...]
    logs: dict[str, dict[str, SessionLog]] = field(default_factory=dict)


def _errors(log: SessionLog) -> tuple[np.ndarray, np.ndarray]:
    e = np.degrees(np.abs(log.q_ref - log.q))
    return e.max(axis=0), e.mean(axis=0)


def _stats(rows: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    a = np.asarray(rows)
    return a.mean(axis=0), (a.std(axis=0, ddof=1) if len(a) > 1 else np.zeros(a.shape[1]))


def run_tracking(tuning: Tuning, seed: int = 0, quick: bool = False, n_seeds: int = 5,
                 progress: Callable[[str], None] | None = None,
                 advance: Callable[[float], None] | None = None) -> TrackingResult:
    """Evaluate tuned controllers on the Fig 10 and Fig 11 scenarios (not the training one): Table
    2 as mean and SD over ``n_seeds`` evaluation seeds (trajectory, disturbance, sensor noise)."""
    seeds = tuple(seed + k for k in range(1, (1 if quick else n_seeds) + 1))
    dur = 1.5 if quick else 4.0
    sc = make_scenarios(1.0 / tuning.plant_params.dt, dur, seeds=seeds)
    table2, fig10, logs = [], [], {}
    for name, ctl in tuning.controllers.items():
        logs[name] = {}
        per = {k: [] for k in ("max", "mean", "rate", "hf", "sat")}
        for s, scen in zip(seeds, sc["fig11"]):
            log = simulate_tracking(ctl, scen, make_plant(tuning.plant_params, s, tuning.plant_kind))
            logs[name][scen.name] = log
            mx, mn = _errors(log)
            per["max"].append(mx)
            per["mean"].append(mn)
            per["rate"].append(torque_rate(log))
            per["hf"].append(hf_power_fraction(log))
            per["sat"].append(np.mean(np.abs(log.tau_motor) >= 0.999 * tuning.limits.tau_max, axis=0))
        st = {k: _stats(v) for k, v in per.items()}
        for j, joint in enumerate(JOINTS):
            table2.append({"controller": name, "joint": joint,
                           "max_abs_error_deg": float(st["max"][0][j]), "max_abs_error_sd": float(st["max"][1][j]),
                           "mean_abs_error_deg": float(st["mean"][0][j]), "mean_abs_error_sd": float(st["mean"][1][j]),
                           "torque_rate_nm_s": float(st["rate"][0][j]), "hf_power_fraction": float(st["hf"][0][j]),
                           "saturated_fraction": float(st["sat"][0][j])})
        for scen in sc["fig10"]:
            log = simulate_tracking(ctl, scen, make_plant(tuning.plant_params, seed, tuning.plant_kind))
            logs[name][scen.name] = log
            mx, mn = _errors(log)
            for j, joint in enumerate(JOINTS):
                fig10.append({"controller": name, "reference": scen.name, "joint": joint,
                              "max_abs_error_deg": float(mx[j]), "mean_abs_error_deg": float(mn[j])})
        if progress:
            progress(f"evaluated {name}")
        if advance:
            advance(1.0 / len(tuning.controllers))
    return TrackingResult(tuning, table2, fig10, seeds, logs)
