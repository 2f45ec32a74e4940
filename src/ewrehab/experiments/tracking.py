"""Trajectory tracking (paper section 3.3, Figs 10-11, Table 2) on the MuJoCo plant.

Every controller is tuned by the same IPSO budget and cost on a training scenario, then all
are evaluated on other scenarios and seeds:

- training: a minimum-jerk sequence with a disturbance (seed 10000 + seed);
- Fig 10: pulse, triangular and sinusoidal references, no disturbance;
- Fig 11 / Table 2: other minimum-jerk sequences with other disturbances (seeds seed+1 .. seed+3).

The patient's arm is attached through the cuff and passive (no muscle torque). The loop is the
robot's :class:`~ewrehab.control.loop.CompliantLoop` with a prescribed trajectory as its
reference source. Cost: ITAE of the joint error (rad) plus ``effort_weight`` times the mean
squared motor torque (N^2 m^2), so that no controller wins by unbounded gains.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy import signal

from ..control.controllers import DESMC, PD
from ..control.fuzzy_pid import AFPID
from ..control.ipso import IPSO, itae
from ..control.loop import CompliantLoop, TrajectorySource
from ..plant.dynamics import PlantParams
from ..plant.mujoco_arm import ArmPlant
from ..control.types import JOINTS
from ..fusion.chain import ChainConfig, robot_chain
from .session import SessionLog, run_session
from .trajectories import minimum_jerk_sequence, reference_signal

CONTROLLERS = {"PD": PD, "AF-PID": AFPID, "DE-SMC": DESMC}
PAPER_TABLE2 = {
    "PD": {"max": (2.56, 1.79, 0.91), "mean": (0.52, 0.47, 0.18)},
    "AF-PID": {"max": (1.91, 1.43, 0.77), "mean": (0.41, 0.23, 0.13)},
    "DE-SMC": {"max": (0.74, 0.66, 0.25), "mean": (0.15, 0.14, 0.08)},
}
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


def simulate_tracking(controller, scenario: Scenario, plant: ArmPlant) -> SessionLog:
    """One closed-loop run of ``controller`` on ``scenario``."""
    chain = robot_chain(ChainConfig(fs_hz=1.0 / plant.dt), plant.params.geometry)
    loop = CompliantLoop(chain, TrajectorySource(scenario.q, scenario.qd, scenario.qdd), controller, joint_channels={})
    return run_session(loop, plant, len(scenario.q), scenario.q[0], disturbance=scenario.dist)


def tracking_cost(log: SessionLog, effort_weight: float) -> float:
    """ITAE of the error (rad, summed over joints) + effort_weight * mean squared torque."""
    err = log.q_ref - log.q
    if not np.all(np.isfinite(err)):
        return float("inf")
    return itae(log.t, err) + effort_weight * float(np.mean(log.tau_motor**2))


@dataclass
class TunedController:
    name: str
    gains: np.ndarray
    names: list[str]
    cost: float
    history: list[float]


@dataclass
class TrackingResult:
    budget: int
    effort_weight: float
    tuned: list[TunedController]
    table2: list[dict]
    fig10: list[dict]
    logs: dict[str, dict[str, SessionLog]] = field(default_factory=dict)


def _errors(log: SessionLog) -> tuple[np.ndarray, np.ndarray]:
    e = np.degrees(np.abs(log.q_ref - log.q))
    return e.max(axis=0), e.mean(axis=0)


@dataclass
class Tuning:
    """Controllers tuned by one IPSO budget and cost on the training scenario."""

    budget: int
    effort_weight: float
    tuned: list[TunedController]
    controllers: dict
    model: object


def tune_controllers(seed: int = 0, quick: bool = False, n_particles: int = 12, n_iter: int = 10,
                     effort_weight: float = 1e-4, plant_params: PlantParams | None = None,
                     progress: Callable[[str], None] | None = None) -> Tuning:
    """Tune PD, AF-PID and DE-SMC with the same IPSO budget and cost on the training scenario."""
    if quick:
        n_particles, n_iter = 4, 2
    plant = ArmPlant(plant_params or PlantParams(), seed=seed)
    train = make_scenarios(1.0 / plant.dt, 1.5 if quick else 4.0, seeds=(), train_seed=seed)["train"][0]
    model = plant.nominal_model(seed=seed)
    tuner = IPSO(n_particles=n_particles, n_iter=n_iter, seed=seed)
    tuned, controllers = [], {}
    for name, cls in CONTROLLERS.items():
        spec = cls.tunable()

        def cost(v: np.ndarray, cls=cls) -> float:
            return tracking_cost(simulate_tracking(cls.from_vector(v, model=model), train, plant), effort_weight)

        res = tuner.minimize(cost, [(lo, hi) for _, lo, hi in spec], x0=cls(model=model).get_gains(),
                             log_scale=[True] * len(spec))
        tuned.append(TunedController(name, res.x, [n for n, _, _ in spec], res.fun, list(res.history)))
        controllers[name] = cls.from_vector(res.x, model=model)
        if progress:
            progress(f"tuned {name}")
    return Tuning(tuner.budget, effort_weight, tuned, controllers, model)


def run_tracking(tuning: Tuning, seed: int = 0, quick: bool = False, plant_params: PlantParams | None = None,
                 progress: Callable[[str], None] | None = None) -> TrackingResult:
    """Evaluate tuned controllers on the Fig 10 and Fig 11 scenarios (not the training one)."""
    plant = ArmPlant(plant_params or PlantParams(), seed=seed)
    sc = make_scenarios(1.0 / plant.dt, 1.5 if quick else 4.0, seeds=tuple(seed + k for k in ((1,) if quick else (1, 2, 3))))
    table2, fig10, logs = [], [], {}
    for name, ctl in tuning.controllers.items():
        logs[name] = {}
        maxes, means = [], []
        for s in sc["fig11"]:
            log = simulate_tracking(ctl, s, plant)
            logs[name][s.name] = log
            mx, mn = _errors(log)
            maxes.append(mx)
            means.append(mn)
        mx, mn = np.max(maxes, axis=0), np.mean(means, axis=0)
        for j, joint in enumerate(JOINTS):
            table2.append({"controller": name, "joint": joint, "max_abs_error_deg": float(mx[j]),
                           "mean_abs_error_deg": float(mn[j])})
        for s in sc["fig10"]:
            log = simulate_tracking(ctl, s, plant)
            logs[name][s.name] = log
            mx, mn = _errors(log)
            for j, joint in enumerate(JOINTS):
                fig10.append({"controller": name, "reference": s.name, "joint": joint,
                              "max_abs_error_deg": float(mx[j]), "mean_abs_error_deg": float(mn[j])})
        if progress:
            progress(f"evaluated {name}")
    return TrackingResult(tuning.budget, tuning.effort_weight, tuning.tuned, table2, fig10, logs)
