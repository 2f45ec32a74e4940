"""Closed-loop simulated session: the virtual subject and the MuJoCo plant around the same
:class:`~ewrehab.control.loop.CompliantLoop` the robot runs. One tick: read the plant's sensors
and the subject's sEMG, run the loop, apply the motor torque and the subject's muscle torque.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..control.loop import CompliantLoop
from ..plant.mujoco_arm import O_CUFF, O_F, O_Q, O_QD, O_QDT, O_QT, O_TAU
from ..control.types import JointState, Reference

# subject(qd) -> (emg (k,) V, muscle torque (3,) N*m, intended direction of the current pulse)
SubjectStep = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, int]]


@dataclass
class SessionLog:
    """Per-tick record (n rows): SI units, joint order (elbow, wrist, radioulnar). ``q``, ``qd``
    are the robot's true state (the simulator's), ``q_meas``, ``qd_meas`` what the controller
    saw (encoders, velocity estimate); ``tau_cmd`` the controller's command, ``tau_motor`` the
    torque that acted (after the drive)."""

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    q_meas: np.ndarray
    qd_meas: np.ndarray
    tau_cmd: np.ndarray
    q_ref: np.ndarray
    qd_ref: np.ndarray
    tau_motor: np.ndarray
    tau_h: np.ndarray
    fused_n: np.ndarray
    measured_n: np.ndarray
    tau_cuff: np.ndarray
    tau_muscle: np.ndarray
    intent_dir: np.ndarray
    emg: np.ndarray


def run_session(loop: CompliantLoop, plant, n_ticks: int, q0: np.ndarray, n_emg: int = 3,
                subject: SubjectStep | None = None, disturbance: np.ndarray | None = None,
                tare_ticks: int = 0) -> SessionLog:
    """Run ``n_ticks`` control periods from rest at ``q0`` (rad); ``disturbance`` (n, 3) N*m on the robot.

    With ``tare_ticks`` the robot first holds ``q0`` for that many ticks with the patient at
    rest (the subject's lead-in), and the loop is tared on those samples before the session.
    """
    dt = plant.dt
    plant.reset(q0)
    loop.reset(q0)
    # the plant's output buffer (rows O_Q .. O_TAU), overwritten by every step: read before stepping
    out = plant.step_fast(np.zeros(3), np.zeros(3))
    q, qd, f_sensor, cuff, applied = out[O_Q], out[O_QD], out[O_F], out[O_CUFF], out[O_TAU]
    q_true, qd_true = out[O_QT], out[O_QDT]
    if tare_ticks > 0:
        hold = Reference(np.asarray(q0, dtype=np.float64), np.zeros(3), np.zeros(3))
        rest = {"emg": np.zeros((tare_ticks, n_emg)), "f": np.zeros((tare_ticks, 3)), "q": np.zeros((tare_ticks, 3))}
        for i in range(tare_ticks):
            emg, tau_mus = (subject(qd)[:2] if subject is not None else (np.zeros(n_emg), np.zeros(3)))
            rest["emg"][i], rest["f"][i], rest["q"][i] = emg, f_sensor, q
            plant.step_fast(loop.controller.update(JointState(q.copy(), qd.copy()), hold, dt), tau_mus)
        loop.tare(rest["emg"] if subject is not None else None, rest["f"], rest["q"])
        loop.reset(q.copy())
    rows = {k: np.zeros((n_ticks, 3)) for k in ("q", "qd", "q_meas", "qd_meas", "tau_cmd", "q_ref", "qd_ref",
                                                  "tau_motor", "tau_h", "fused_n", "measured_n", "tau_cuff",
                                                  "tau_muscle")}
    intent = np.zeros(n_ticks, dtype=np.int64)
    emg_log = np.zeros((n_ticks, n_emg))
    zeros_emg = np.zeros(n_emg)
    tau_mus = np.zeros(3)
    for i in range(n_ticks):
        if subject is not None:
            emg, tau_mus, intent[i] = subject(qd)
            emg_log[i] = emg
        else:
            emg = zeros_emg
        rows["q"][i], rows["qd"][i] = q_true, qd_true
        rows["q_meas"][i], rows["qd_meas"][i] = q, qd
        tau = loop.tick(emg, f_sensor, rows["q_meas"][i], rows["qd_meas"][i], dt)
        rows["tau_cmd"][i] = tau
        dist = None if disturbance is None else disturbance[i]
        rows["q_ref"][i], rows["qd_ref"][i] = loop.ref.q, loop.ref.qd
        rows["tau_h"][i], rows["fused_n"][i], rows["measured_n"][i] = loop.tau_h, loop.fused, loop.measured
        rows["tau_cuff"][i], rows["tau_muscle"][i] = cuff, tau_mus
        plant.step_fast(tau, tau_mus, dist)
        rows["tau_motor"][i] = applied
    return SessionLog(t=np.arange(n_ticks) * dt, intent_dir=intent, emg=emg_log, **rows)
