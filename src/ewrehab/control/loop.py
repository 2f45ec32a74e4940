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
from numba import njit, vectorize

from ..errors import UserInputError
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


@njit(cache=True, nogil=True)
def handle_deadband(f: float, lever: float, deadband_n: float) -> float:
    """Joint torque (N*m) from a fused handle force f (N) at lever (m): zero inside +-deadband_n,
    ``sign(f) (|f| - deadband_n) lever`` outside (continuous)."""
    excess = abs(f) - deadband_n
    if not excess > 0.0:
        return 0.0
    sg = 1.0 if f > 0.0 else (-1.0 if f < 0.0 else 0.0)
    return sg * excess * lever


@vectorize(["float64(float64, float64, float64)"], cache=True)
def _deadband_ufunc(f: float, lever: float, deadband_n: float) -> float:
    return handle_deadband(f, lever, deadband_n)


def deadband_torque(fused_n: np.ndarray, lever_m: np.ndarray, deadband_n: float) -> np.ndarray:
    """Joint torques (N*m) from fused handle forces (N): zero inside +-deadband, continuous outside
    (:func:`handle_deadband` elementwise, numpy broadcasting)."""
    return _deadband_ufunc(fused_n, lever_m, deadband_n)


# Columns of CompliantLoop's gather table: joint, and the chain-output indices of its channel's
# fused force, lever and measured force.
G_JOINT, G_FUSED, G_LEVER, G_MEAS = range(4)


@njit(cache=True, nogil=True)
def interaction_tick(out: np.ndarray, gather: np.ndarray, deadband_n: float, force_only: bool,
                     buf: np.ndarray) -> None:
    """Per joint (``gather`` rows, ``G_*`` columns) pick the channel's fused and measured force
    (N) from the chain output ``out`` and deadband the fused one (the measured one when
    ``force_only``) into a joint torque (N*m): ``buf`` (3, 3) rows = fused, measured, tau_h;
    joints without a channel get zeros."""
    for r in range(3):
        for j in range(3):
            buf[r, j] = 0.0
    for i in range(gather.shape[0]):
        j = gather[i, G_JOINT]
        f = out[gather[i, G_FUSED]]
        fm = out[gather[i, G_MEAS]]
        buf[0, j] = f
        buf[1, j] = fm
        buf[2, j] = handle_deadband(fm if force_only else f, out[gather[i, G_LEVER]], deadband_n)


class CompliantLoop:
    """Chain -> deadband -> reference source -> controller, one :meth:`tick` per control period.

    ``joint_channels`` maps each joint index (0 elbow, 1 wrist, 2 radioulnar) to the chain's
    fused channel that drives it; joints without a channel get no interaction torque. After each
    tick ``fused`` and ``measured`` (N) hold the joints' channel forces, ``tau_h`` (N*m) the
    deadbanded interaction torque (arrays updated in place) and ``ref`` the reference.

    ``force_only`` (set between ticks, e.g. by the runtime when the safety supervisor declares
    the sEMG unusable) drives the interaction torque from the measured force instead of the
    fused one: force-only fusion, K = 1. ``q0`` (rad, default zeros) is the pose the
    constructor resets to.
    """

    def __init__(self, chain: IntentionChain, reference: ReferenceSource, controller: Controller,
                 joint_channels: dict[int, int], deadband_n: float = 2.0, q0: np.ndarray | None = None) -> None:
        self.chain = chain
        self.reference = reference
        self.controller = controller
        self.joint_channels = dict(joint_channels)
        self.deadband_n = deadband_n
        self.force_only = False
        self._joints = np.array(sorted(self.joint_channels), dtype=np.int64)
        self._chans = np.array([self.joint_channels[j] for j in self._joints], dtype=np.int64)
        lay = chain.layout
        self._fused, self._lever, self._meas = lay["fused"], lay["lever"], lay["f_measured"]
        # flat indices into the chain output (negative indices resolved as numpy would; bad ones raise here)
        m = self._fused.stop - self._fused.start
        joints, chans = np.arange(3)[self._joints], np.arange(m)[self._chans]
        self._gather = np.ascontiguousarray(np.stack(
            [joints, self._fused.start + chans, self._lever.start + chans, self._meas.start + chans], axis=1),
            dtype=np.int64)
        self.reset(np.zeros(3) if q0 is None else q0)

    def reset(self, q0: np.ndarray) -> None:
        """Rest at ``q0`` (rad): chain, reference and controller restarted."""
        self.chain.reset()
        self.reference.reset(np.asarray(q0, dtype=np.float64))
        self.controller.reset()
        self._buf = np.zeros((3, 3))
        self.fused, self.measured, self.tau_h = self._buf[0], self._buf[1], self._buf[2]
        self.ref = Reference(np.asarray(q0, dtype=np.float64).copy(), np.zeros(3), np.zeros(3))
        self._out = np.zeros(self.chain.layout["lever"].stop)  # the chain's newest output (none yet: no force)
        self.emg_samples = 0

    def tare(self, emg_rest: np.ndarray | None, f_sensor_rest: np.ndarray, q_rest: np.ndarray) -> None:
        """Zero the force sensor (and learn the sEMG rest thresholds) from rest samples; see
        :meth:`~ewrehab.fusion.chain.IntentionChain.fit_rest`."""
        self.chain.fit_rest(emg_rest, f_sensor_rest, q_rest)

    def tick(self, emg: np.ndarray, f_sensor: np.ndarray, q: np.ndarray, qd: np.ndarray, dt: float) -> np.ndarray:
        """One control period with one sEMG sample: sEMG (k,) V, sensor force (3,) N, joint state
        (rad, rad/s) -> motor torque (3,) N*m. The chain runs at the control rate."""
        self._out = self.chain.step(emg, f_sensor=f_sensor, q=q)
        return self._control(q, qd, dt)

    def tick_block(self, emg: np.ndarray, f_sensor: np.ndarray, q: np.ndarray, qd: np.ndarray, dt: float) -> np.ndarray:
        """One control period with every sEMG sample that arrived since the last one: ``emg``
        (n, k) V, oldest first, n >= 0, at the chain's own rate (``chain.config.fs_hz``). The
        chain runs once per sample, each with this period's sensor force (3,) N and joint angles
        (held over the block); the control uses the chain's newest output (n = 0: the previous
        one, no sample repeated). ``emg_samples`` counts the samples the chain consumed.
        Returns the motor torque (3,) N*m; with one sample per period this is :meth:`tick`."""
        if np.ndim(emg) != 2:
            raise UserInputError(f"emg must be a block (n, k), got shape {np.shape(emg)}")
        for i in range(emg.shape[0]):
            self._out = self.chain.step(emg[i], f_sensor=f_sensor, q=q)
        self.emg_samples += emg.shape[0]
        return self._control(q, qd, dt)

    def _control(self, q: np.ndarray, qd: np.ndarray, dt: float) -> np.ndarray:
        interaction_tick(self._out, self._gather, self.deadband_n, self.force_only, self._buf)
        self.ref = self.reference.update(self.tau_h, dt)
        return self.controller.update(JointState(q, qd), self.ref, dt)
