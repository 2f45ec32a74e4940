"""Compliance control experiment (paper section 4.2, Figs 15-16, Eq 32, Table 3).

The virtual subject trains one joint at a time actively (elbow flexion/extension, wrist
adduction/abduction, radioulnar supination/pronation), alternating directions, in closed loop
with the MuJoCo plant through the robot's :class:`~ewrehab.control.loop.CompliantLoop`
(intention chain -> 2 N deadband -> admittance -> controller).

Delays (Fig 16): for each intended pulse, from the subject's movement onset (the neural drive's
onset, known in simulation) to the robot's motion onset, the first instant the joint velocity
in the intended direction exceeds ``onset_fraction`` of that pulse's peak velocity. ``t_pos``
averages the positive pulses, ``t_neg`` the negative ones. Eq 32:
``lambda = 1 / ((1/2N) sum (t_pos + t_neg) / t_react)``, with ``t_react`` measured in the
reference configuration (measured force only, PD), so lambda = 1 there by construction.

sEMG force models are calibrated per session on an isometric trial (robot held at the start
pose) of the same subject, before the active training.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..control.admittance import AdmittanceFilter, AdmittanceParams, VariableDampingParams
from ..control.loop import CompliantLoop, TrajectorySource
from ..plant.dynamics import PlantParams
from ..plant.mujoco_arm import ArmPlant
from ..control.types import JOINTS
from ..fusion.chain import JOINT_CHANNELS, ChainConfig, robot_chain
from ..sensing.emg_force import QuadraticForceModel
from ..subject.protocol import ProtocolConfig
from ..subject.virtual import VirtualSubject
from .session import SessionLog, run_session

PAPER_TABLE3 = {"PD": (1.23, 0.78, 1.62), "AF-PID": (1.28, 0.45, 1.56), "DE-SMC": (1.39, 0.34, 1.77)}
Q0 = np.radians([-62.5, 0.0, 0.0])
TARE_TICKS = 1000  # 1 s of the subject's 2 s lead-in rest, robot holding Q0


def subject_stepper(subject: VirtualSubject) -> Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, int]]:
    """Adapter: the subject's closed-loop step as the session driver expects it
    (:meth:`VirtualSubject.step_arrays`: views the next tick overwrites, which ``run_session``
    copies into its log and hands on the same tick)."""
    return subject.step_arrays


def _new_subject(seed: int, joint: str, cycles: int, fs_hz: float) -> VirtualSubject:
    subj = VirtualSubject(seed=seed, protocol=ProtocolConfig(mode="active_training", joint=joint))
    subj.start(fs_hz=fs_hz, closed_loop=True)
    return subj


def session_ticks(subject: VirtualSubject, cycles: int) -> int:
    """Ticks covering ``cycles`` intended pulses and a little settling."""
    return int(round((subject.pulse_end_s(cycles) + 0.5) * subject.fs_hz))


def calibrate_models(seed: int, joint: str, plant: ArmPlant, controller, cycles: int,
                     chain_config: ChainConfig) -> dict[str, QuadraticForceModel]:
    """Isometric calibration: the robot holds the start pose; fit RMS -> measured force per muscle."""
    fs = 1.0 / plant.dt
    subj = _new_subject(seed + 1000, joint, cycles, fs)
    n = session_ticks(subj, cycles)
    hold = np.repeat(Q0[None, :], n, axis=0)
    chain = robot_chain(chain_config.model_copy(update={"gain": 1.0}), plant.params.geometry)
    loop = CompliantLoop(chain, TrajectorySource(hold, np.zeros_like(hold), np.zeros_like(hold)), controller,
                         joint_channels=JOINT_CHANNELS)
    log = run_session(loop, plant, n, Q0, subject=subject_stepper(subj), tare_ticks=TARE_TICKS)
    rms = chain_config.model_copy(update={"fs_hz": fs}).emg_rms(log.emg)
    models: dict[str, QuadraticForceModel] = {}
    if joint == "elbow":
        models["biceps"] = QuadraticForceModel("biceps", 1).fit(rms[:, 0], np.maximum(log.measured_n[:, 0], 0.0))
    elif joint == "radioulnar":
        f = log.measured_n[:, 2]
        models["supinator"] = QuadraticForceModel("supinator", 1).fit(rms[:, 2], np.maximum(f, 0.0))
        models["pronator"] = QuadraticForceModel("pronator_teres", -1).fit(rms[:, 1], np.maximum(-f, 0.0))
    return models


@dataclass
class DelayResult:
    """Delays of one configuration on one joint, s."""

    t_pos_s: float
    t_neg_s: float
    per_cycle: list[tuple[int, float]]
    peak_jerk: float
    log: SessionLog | None = None

    def ratio(self, t_react_s: float) -> float:
        """Eq 32's (1/2N) sum (t_pos + t_neg) / t_react over the cycles."""
        return float(np.mean([d for _, d in self.per_cycle]) / t_react_s)


def motion_delays(log: SessionLog, joint: int, cycles: list[tuple[float, float, int]], fs_hz: float,
                  onset_fraction: float = 0.2) -> list[tuple[int, float]]:
    """(direction, delay s) per intended pulse: drive onset -> robot velocity onset."""
    out = []
    qd = log.qd[:, joint]
    for onset, offset, d in cycles:
        i0, i1 = int(onset * fs_hz), int((offset + 0.5) * fs_hz)
        if i1 > len(qd):  # a pulse the session did not follow to its end
            continue
        v = d * qd[i0:i1]
        thr = onset_fraction * v.max()
        if thr <= 0 or v[0] >= thr:  # no motion, or still moving from before: no clean onset
            continue
        out.append((d, int(np.argmax(v >= thr)) / fs_hz))
    return out


def peak_jerk(log: SessionLog, joint: int, fs_hz: float) -> float:
    """Largest |d^3 q / dt^3| of the robot joint (rad/s^3), from the measured velocity, 10 ms smoothing."""
    w = max(1, int(0.01 * fs_hz))
    qd = np.convolve(log.qd[:, joint], np.ones(w) / w, mode="same")
    acc = np.gradient(qd, 1 / fs_hz)
    acc = np.convolve(acc, np.ones(w) / w, mode="same")
    return float(np.max(np.abs(np.gradient(acc, 1 / fs_hz))[w:-w]))


# Pure mass-damper (K_a = 0): the robot rests where the patient leaves it. The radioulnar mass and
# damping are 10x and 6x the rule's defaults: lighter, that joint oscillates with the cuff (see docs).
ADMITTANCE = AdmittanceParams(m_a=(0.2, 0.05, 0.05), b_a=(2.0, 0.8, 0.5))


def run_configuration(seed: int, joint: str, plant: ArmPlant, controller, chain_config: ChainConfig,
                      models: dict[str, QuadraticForceModel], cycles: int,
                      admittance: AdmittanceParams = ADMITTANCE, keep_log: bool = False) -> DelayResult:
    """One active-training session of ``joint``; delays and peak jerk of that joint."""
    fs = 1.0 / plant.dt
    j = JOINTS.index(joint)
    subj = _new_subject(seed, joint, cycles, fs)
    n = session_ticks(subj, cycles)
    chain = robot_chain(chain_config, plant.params.geometry, models.get("biceps"), models.get("supinator"),
                        models.get("pronator"))
    loop = CompliantLoop(chain, AdmittanceFilter(admittance, Q0), controller, joint_channels=JOINT_CHANNELS)
    log = run_session(loop, plant, n, Q0, subject=subject_stepper(subj), tare_ticks=TARE_TICKS)
    t0 = TARE_TICKS / fs  # the session log starts after the tare
    per = motion_delays(log, j, [(a - t0, b - t0, d) for a, b, d in subj.cycles_until((n + TARE_TICKS) / fs)], fs)
    pos = [d for s, d in per if s > 0]
    neg = [d for s, d in per if s < 0]
    return DelayResult(float(np.mean(pos)) if pos else float("nan"), float(np.mean(neg)) if neg else float("nan"),
                       per, peak_jerk(log, j, fs), log if keep_log else None)


@dataclass
class ComplianceResult:
    """Table 3, t_react per joint, and the variable-damping comparison."""

    table3: list[dict]
    t_react_ms: dict[str, float]
    variable_damping: list[dict]
    gain: float
    cycles: int
    logs: dict[str, SessionLog] = field(default_factory=dict)


def run_compliance(controllers: dict, reference_controller, seed: int = 0, quick: bool = False,
                   gain: float | None = None,
                   plant_params: PlantParams | None = None,
                   progress: Callable[[str], None] | None = None) -> ComplianceResult:
    """Table 3 for ``controllers`` (name -> controller, tuned) with the fused input, against the
    reference configuration (measured force only, ``reference_controller`` = PD); ``gain`` None
    is the chain's default."""
    cycles = 4 if quick else 10
    base = ChainConfig(min_duration_ms=20.0)
    gain = base.gain if gain is None else gain
    table3, vd_rows, t_react_ms, logs = [], [], {}, {}
    vd = ADMITTANCE.model_copy(update={"variable_damping": VariableDampingParams()})
    for joint in JOINTS:
        plant = ArmPlant(plant_params or PlantParams(), seed=seed)
        models = calibrate_models(seed, joint, plant, reference_controller, cycles, base)
        ref = run_configuration(seed, joint, plant, reference_controller, base.model_copy(update={"gain": 1.0}), {}, cycles)
        t_react = 0.5 * (ref.t_pos_s + ref.t_neg_s)
        t_react_ms[joint] = 1e3 * t_react
        fused_cfg = base.model_copy(update={"gain": gain})
        for name, ctl in controllers.items():
            r = run_configuration(seed, joint, plant, ctl, fused_cfg, models, cycles, keep_log=(name == "DE-SMC"))
            if r.log is not None:
                logs[joint] = r.log
            table3.append({"controller": name, "joint": joint, "lambda": 1.0 / r.ratio(t_react),
                           "t_pos_ms": 1e3 * r.t_pos_s, "t_neg_ms": 1e3 * r.t_neg_s, "peak_jerk_rad_s3": r.peak_jerk})
            if name == "DE-SMC":
                v = run_configuration(seed, joint, plant, ctl, fused_cfg, models, cycles, admittance=vd)
                vd_rows.append({"joint": joint, "damping": "constant", "lambda": 1.0 / r.ratio(t_react),
                                "peak_jerk_rad_s3": r.peak_jerk})
                vd_rows.append({"joint": joint, "damping": "variable", "lambda": 1.0 / v.ratio(t_react),
                                "peak_jerk_rad_s3": v.peak_jerk})
        if progress:
            progress(f"compliance {joint}")
    return ComplianceResult(table3, t_react_ms, vd_rows, gain, cycles, logs)
