"""What makes the simulated robot behave like hardware: the drive between the controller's
torque command and the joint, the joint encoders and velocity estimate, and the force
sensor's bias drift.

:class:`HardwareParams` is a field of :class:`~ewrehab.plant.dynamics.PlantParams`
(``hardware=None`` is the ideal plant: exact state, torque acting in the tick it is
computed, no drift). :class:`~ewrehab.plant.mujoco_arm.ArmPlant` runs the two kernels here
around every MuJoCo step, so everything that wraps the plant (the experiments, the runtime's
sim backend) sees the same imperfections. Each figure and its source is in docs/plant.md,
"Hardware imperfections". SI units: rad, rad/s, N*m, N*m/s, N, s, Hz.
"""

from __future__ import annotations

import math
from typing import Annotated

import numpy as np
from numba import njit
from pydantic import Field

from ..validated import ValidatedModel

_Pos = Annotated[float, Field(gt=0.0)]
_NonNeg = Annotated[float, Field(ge=0.0)]

#: 1024-line quadrature encoder (4096 counts per motor turn) behind gears of 100, 50, 50.
ENCODER_COUNTS_PER_REV = (4096.0 * 100, 4096.0 * 50, 4096.0 * 50)
#: 12-bit current reference over +-torque limit (30, 8, 8 N*m): 2 * limit / 4096.
TORQUE_RESOLUTION_NM = (60.0 / 4096, 16.0 / 4096, 16.0 / 4096)


class HardwareParams(ValidatedModel):
    """Sensor and actuator imperfections (defaults: a small geared servo drive; docs/plant.md).

    * ``encoder_counts_per_rev`` joint-side counts per revolution (0: exact angle);
    * ``velocity_filter_hz`` cut-off of the first-order low-pass on the encoder's backward
      difference, as a drive estimates speed (``None``: the simulator's exact velocity);
    * ``actuation_delay_ticks`` control periods between computing a command and its acting
      (1: the command computed at tick k acts during tick k + 1);
    * ``torque_resolution_nm`` quantum of the torque (current) reference (0: none);
    * ``torque_rate_limit_nm_s`` slew limit of the torque reference (``None``: none);
    * ``current_loop_hz`` bandwidth of the first-order current loop (``None``: instantaneous);
    * ``sensor_drift_n_per_sqrt_s`` random-walk density of the force sensor's bias (0: none).
    """

    encoder_counts_per_rev: tuple[_NonNeg, _NonNeg, _NonNeg] = ENCODER_COUNTS_PER_REV
    velocity_filter_hz: float | None = Field(200.0, gt=0.0, le=1e5)
    actuation_delay_ticks: int = Field(1, ge=0, le=16)
    torque_resolution_nm: tuple[_NonNeg, _NonNeg, _NonNeg] = TORQUE_RESOLUTION_NM
    torque_rate_limit_nm_s: tuple[_Pos, _Pos, _Pos] | None = (3000.0, 800.0, 800.0)
    current_loop_hz: float | None = Field(1000.0, gt=0.0, le=1e6)
    sensor_drift_n_per_sqrt_s: float = Field(0.01, ge=0.0, le=100.0)

    @classmethod
    def ideal(cls) -> "HardwareParams":
        """Every imperfection off: behaves like ``hardware=None`` (tested)."""
        return cls(encoder_counts_per_rev=(0.0, 0.0, 0.0), velocity_filter_hz=None, actuation_delay_ticks=0,
                   torque_resolution_nm=(0.0, 0.0, 0.0), torque_rate_limit_nm_s=None, current_loop_hz=None,
                   sensor_drift_n_per_sqrt_s=0.0)

    def loop_delay_s(self, dt: float) -> float:
        """Equivalent dead time of the feedback path, s: the actuation delay, half a period of
        zero-order hold, half a period of the backward difference, and the first-order lags of
        the current loop and the velocity filter (1 / (2 pi f) each)."""
        d = (self.actuation_delay_ticks + 0.5) * dt
        if self.velocity_filter_hz is not None:
            d += 0.5 * dt + 1.0 / (2.0 * math.pi * self.velocity_filter_hz)
        if self.current_loop_hz is not None:
            d += 1.0 / (2.0 * math.pi * self.current_loop_hz)
        return d


# Packed parameters (N_HPAR,): encoder quantum (3) rad, torque quantum (3) N*m, slew per tick (3)
# N*m (inf: off), velocity-filter and current-loop smoothing factors (0..1, 1 = off), drift
# step sigma (N), delay ticks, velocity exact flag.
H_ENC, H_TRES, H_SLEW, H_VEL, H_CUR, H_DRIFT, H_DELAY, H_VEXACT = 0, 3, 6, 9, 10, 11, 12, 13
N_HPAR = 14
# State (N_HST, 3): previous encoder angle, velocity estimate, slew-limited reference, applied
# torque; then the delay line (actuation_delay_ticks rows).
S_QPREV, S_V, S_REF, S_TAU, S_LINE = 0, 1, 2, 3, 4


def pack_hardware(h: HardwareParams, dt: float) -> np.ndarray:
    """:class:`HardwareParams` as the kernels' parameter vector for control period ``dt`` s."""
    hp = np.zeros(N_HPAR)
    counts = np.asarray(h.encoder_counts_per_rev, dtype=float)
    hp[H_ENC : H_ENC + 3] = np.where(counts > 0, 2.0 * math.pi / np.where(counts > 0, counts, 1.0), 0.0)
    hp[H_TRES : H_TRES + 3] = h.torque_resolution_nm
    hp[H_SLEW : H_SLEW + 3] = np.inf if h.torque_rate_limit_nm_s is None else np.asarray(h.torque_rate_limit_nm_s) * dt
    hp[H_VEL] = 1.0 if h.velocity_filter_hz is None else 1.0 - math.exp(-2.0 * math.pi * h.velocity_filter_hz * dt)
    hp[H_CUR] = 1.0 if h.current_loop_hz is None else 1.0 - math.exp(-2.0 * math.pi * h.current_loop_hz * dt)
    hp[H_DRIFT] = h.sensor_drift_n_per_sqrt_s * math.sqrt(dt)
    hp[H_DELAY] = h.actuation_delay_ticks
    hp[H_VEXACT] = 1.0 if h.velocity_filter_hz is None else 0.0
    return hp


def new_state(h: HardwareParams) -> np.ndarray:
    """Zeroed kernel state for ``h`` (at rest, nothing in the delay line)."""
    return np.zeros((S_LINE + h.actuation_delay_ticks, 3))


@njit(cache=True, nogil=True)
def quantise(x: float, step: float) -> float:
    """x rounded to the nearest multiple of ``step`` (``step`` 0: x)."""
    return step * math.floor(x / step + 0.5) if step > 0.0 else x


@njit(cache=True, nogil=True)
def actuator_tick(hp: np.ndarray, hs: np.ndarray, lim: np.ndarray, cmd: np.ndarray, tau: np.ndarray) -> None:
    """One tick of the drive: the command leaves the delay line ``H_DELAY`` ticks later, is
    saturated at +-lim, quantised, slew-limited and passed through the current loop; ``tau``
    (3, N*m) is the torque that acts on the joint during this tick."""
    d = int(hp[H_DELAY])
    for j in range(3):
        if d > 0:
            u = hs[S_LINE, j]
            for k in range(d - 1):
                hs[S_LINE + k, j] = hs[S_LINE + k + 1, j]
            hs[S_LINE + d - 1, j] = cmd[j]
        else:
            u = cmd[j]
        u = min(max(u, -lim[j]), lim[j])
        u = min(max(quantise(u, hp[H_TRES + j]), -lim[j]), lim[j])
        r = hs[S_REF, j]
        s = hp[H_SLEW + j]
        r = min(max(u, r - s), r + s)
        hs[S_REF, j] = r
        y = r if hp[H_CUR] >= 1.0 else hs[S_TAU, j] + hp[H_CUR] * (r - hs[S_TAU, j])
        hs[S_TAU, j] = y
        tau[j] = y


@njit(cache=True, nogil=True)
def drive_tick(hp: np.ndarray, hs: np.ndarray, lim: np.ndarray, cmd: np.ndarray, tmus: np.ndarray, tdist: np.ndarray,
               tau: np.ndarray, bias: np.ndarray, drift: np.ndarray) -> bool:
    """Check the three inputs are finite (False, nothing changed, if not), run
    :func:`actuator_tick` into ``tau`` and add the drift step ``drift`` (3, N) to the sensor ``bias``."""
    for j in range(3):
        if not (math.isfinite(cmd[j]) and math.isfinite(tmus[j]) and math.isfinite(tdist[j])):
            return False
    actuator_tick(hp, hs, lim, cmd, tau)
    for j in range(3):
        bias[j] += drift[j]
    return True


@njit(cache=True, nogil=True)
def encoder_tick(hp: np.ndarray, hs: np.ndarray, q_true: np.ndarray, qd_true: np.ndarray, dt: float, advance: bool,
                 q: np.ndarray, qd: np.ndarray) -> None:
    """Encoder angle (the count below the true angle, rad) into ``q`` and the drive's velocity
    estimate (rad/s) into ``qd``: the backward difference of the counts through a first-order
    low-pass, or the exact velocity when ``H_VEXACT``. ``advance`` False re-reads the current
    estimate without updating the filter (an observation between ticks)."""
    for j in range(3):
        res = hp[H_ENC + j]
        qm = res * math.floor(q_true[j] / res) if res > 0.0 else q_true[j]
        if advance:
            v_raw = (qm - hs[S_QPREV, j]) / dt
            hs[S_QPREV, j] = qm
            hs[S_V, j] += hp[H_VEL] * (v_raw - hs[S_V, j])
        q[j] = qm
        qd[j] = qd_true[j] if hp[H_VEXACT] > 0.0 else hs[S_V, j]


def reset_state(hp: np.ndarray, hs: np.ndarray, q0: np.ndarray) -> None:
    """Rest at true angles q0 (rad): delay line, slew reference and torque zero, the encoder's
    previous count at q0's count, velocity estimate 0."""
    hs[:] = 0.0
    for j in range(3):
        res = hp[H_ENC + j]
        hs[S_QPREV, j] = res * math.floor(q0[j] / res) if res > 0.0 else q0[j]
