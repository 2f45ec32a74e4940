"""The compliant control loop of Fig 8, built from plain update functions (python-control style).

One tick: the intention chain fuses sEMG and the handle force (sensing + fusion), the fused
handle force beyond the intention deadband becomes a joint torque, a reference source (the
admittance model, or a prescribed trajectory) turns it into the desired motion, and the
inner-loop controller returns the motor torque. The loop does not know whether the data come
from the simulated plant or from hardware; the runtime and the experiments drive the same
object.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from ..fusion.chain import IntentionChain
from .types import Controller, JointState, Reference


class ReferenceSource(Protocol):
    """Desired motion from the interaction torque: the admittance model or a fixed trajectory."""

    def reset(self, q0: np.ndarray) -> None:
        """Start at joint angles ``q0`` (rad), at rest."""

    def update(self, tau_h: np.ndarray, dt: float) -> Reference:
        """Next reference for interaction torque ``tau_h`` (3,) N*m over ``dt`` s."""


class TrajectorySource:
    """A prescribed trajectory (n, 3) sampled at the control period; ignores the interaction torque."""

    def __init__(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> None:
        self.q = np.asarray(q, dtype=np.float64)
        self.qd = np.asarray(qd, dtype=np.float64)
        self.qdd = np.asarray(qdd, dtype=np.float64)
        self.reset(self.q[0])

    def reset(self, q0: np.ndarray) -> None:
        self.i = 0

    def update(self, tau_h: np.ndarray, dt: float) -> Reference:
        i = min(self.i, len(self.q) - 1)
        self.i += 1
        return Reference(self.q[i], self.qd[i], self.qdd[i])


def deadband_torque(fused_n: np.ndarray, lever_m: np.ndarray, deadband_n: float) -> np.ndarray:
    """Joint torques (N*m) from fused handle forces (N): zero inside +-deadband, continuous outside."""
    excess = np.abs(fused_n) - deadband_n
    return np.where(excess > 0.0, np.sign(fused_n) * excess * lever_m, 0.0)


class CompliantLoop:
    """Chain -> deadband -> reference source -> controller, one :meth:`tick` per control period.

    ``joint_channels`` maps each joint index (0 elbow, 1 wrist, 2 radioulnar) to the chain's
    fused channel that drives it; joints without a channel get no interaction torque.
    """

    def __init__(self, chain: IntentionChain, reference: ReferenceSource, controller: Controller,
                 joint_channels: dict[int, int], deadband_n: float = 2.0) -> None:
        self.chain = chain
        self.reference = reference
        self.controller = controller
        self.joint_channels = dict(joint_channels)
        self.deadband_n = deadband_n
        self._joints = np.array(sorted(self.joint_channels), dtype=np.int64)
        self._chans = np.array([self.joint_channels[j] for j in self._joints], dtype=np.int64)
        lay = chain.layout
        self._fused, self._lever, self._meas = lay["fused"], lay["lever"], lay["f_measured"]
        self.reset(np.zeros(3))

    def reset(self, q0: np.ndarray) -> None:
        """Rest at ``q0`` (rad): chain, reference and controller restarted."""
        self.chain.reset()
        self.reference.reset(np.asarray(q0, dtype=np.float64))
        self.controller.reset()
        self.tau_h = np.zeros(3)
        self.fused = np.zeros(3)
        self.measured = np.zeros(3)
        self.ref = Reference(np.asarray(q0, dtype=np.float64).copy(), np.zeros(3), np.zeros(3))

    def tare(self, emg_rest: np.ndarray | None, f_sensor_rest: np.ndarray, q_rest: np.ndarray) -> None:
        """Zero the force sensor (and learn the sEMG rest thresholds) from rest samples; see
        :meth:`~ewrehab.fusion.chain.IntentionChain.fit_rest`."""
        self.chain.fit_rest(emg_rest, f_sensor_rest, q_rest)

    def tick(self, emg: np.ndarray, f_sensor: np.ndarray, q: np.ndarray, qd: np.ndarray, dt: float) -> np.ndarray:
        """One control period: sEMG (k,) V, sensor force (3,) N, joint state (rad, rad/s) -> motor torque (3,) N*m."""
        out = self.chain.step(emg, f_sensor=f_sensor, q=q)
        fused = out[self._fused][self._chans]
        lever = out[self._lever][self._chans]
        self.fused[:] = 0.0
        self.fused[self._joints] = fused
        self.measured[:] = 0.0
        self.measured[self._joints] = out[self._meas][self._chans]
        self.tau_h[:] = 0.0
        self.tau_h[self._joints] = deadband_torque(fused, lever, self.deadband_n)
        self.ref = self.reference.update(self.tau_h, dt)
        return self.controller.update(JointState(q, qd), self.ref, dt)
