"""The compiled twin of the MuJoCo plant: the same robot, arm, cuff and equations of motion in
one numba kernel per tick, for studies and tuning where MuJoCo's per-step cost dominates.

The two chains of the MJCF (robot and human arm on the same three axes) are integrated as
MuJoCo integrates them, with ``implicitfast`` at ``n_substeps`` per tick:

* each chain's ``M(q) qdd + C(q, qd) qd + G(q)`` from :mod:`ewrehab.plant.dynamics` (M by
  ``mass_into_ws``, ``C qd + G`` by Newton-Euler in ``bias_into_ws``; robot links + handle +
  armature; human forearm + hand), the joints' viscous damping, the human
  joints' passive stiffness about their rest angles, the cuff as one spring-damper per joint on
  ``q_human - q_robot``, the motor torque and disturbance on the robot, the muscle torques on
  the human joints;
* the robot's Coulomb friction and mechanical limits as MuJoCo's soft constraints (friction
  loss bounded by ``coulomb_friction_nm``, reference acceleration ``-b v``; limits one-sided
  with ``-b v - k r``; ``solref`` / ``solimp`` of the MJCF, regulariser ``(1 - d) / d`` times the
  joint's inverse weight at q = 0), solved exactly by projected Gauss-Seidel;
* then ``(M + h D) qdd = f`` with D the joint and cuff damping (implicit damping), velocity
  then position updated (semi-implicit Euler).

:class:`TwinPlant` is :class:`~ewrehab.plant.mujoco_arm.SimulatedArm` with this kernel in
place of ``mj_step``: the same encoders, drive, sensor, noise and drift (plant/hardware.py),
so it steps and reads exactly like :class:`~ewrehab.plant.mujoco_arm.ArmPlant`. How closely
the two agree is tested (tests/test_twin.py) and stated in docs/plant.md. SI units throughout.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ..errors import UserInputError
from .dynamics import D_ARM, N_DWS, N_DYN, PlantParams, _inertial_vector, _pack_dynamics, bias_into_ws, mass_into_ws
from .mujoco_arm import _FRICTION_TIMECONST_S, ArmPlant, SimulatedArm

__all__ = ["PLANTS", "TwinPlant", "make_plant", "pack_twin", "twin_step"]

_ROBOT_LINKS = (0, 1, 2, 3)  # robot elbow link, platform, ring, handle (dynamics._LINK_NAMES)
_HUMAN_LINKS = (4, 5)  # human forearm, hand
# MJCF constraint settings (models/ewrehab_arm.xml defaults): friction solimp d = 0.9999, limits
# solref (0.005 s, 1), solimp (0.9, 0.95, 0.001 rad, 0.5, 2).
_FRICTION_D = 0.9999
_LIMIT_TIMECONST_S, _LIMIT_DAMPRATIO = 0.005, 1.0
_LIMIT_SOLIMP = (0.9, 0.95, 0.001, 0.5, 2.0)
_PGS_SWEEPS, _PGS_TOL = 50, 1e-10  # sweeps at most; N*m change of a sweep that ends it

# Layout of the twin's parameter vector: robot and human chain dynamics (``D_*`` layout each), then
# per joint (3 each): robot damping, human damping, cuff stiffness, cuff damping, human stiffness,
# human rest angle, Coulomb friction, range low, range high, the robot joints' inverse weight at q = 0;
# then the substep h (s), the substep count, the friction's b and R factor (1 - d) / d.
T_DR, T_DH = 0, N_DYN
T_BR = 2 * N_DYN
T_BH, T_KC, T_BC, T_KH, T_REST, T_FRIC, T_LO, T_HI, T_IW = (T_BR + 3 * k for k in range(1, 10))
T_H = T_BR + 30
T_NSUB, T_FB, T_FR = T_H + 1, T_H + 2, T_H + 3
N_TPAR = T_H + 4
# Scratch rows of twin_step's ws (N_TWS, 6): 0-2 robot M, 3-5 human M, 6-8 unused, 9-11 robot M^-1,
# 12-17 the 6x6 (M + h D) and its Cholesky factor, 18 the force, 19 the acceleration, 20 bias,
# 21-23 constraint rows (joint, sign, lower bound), 24-26 (upper bound, aref, R), 27 force, 28 a_unc.
N_TWS = 29


def pack_twin(p: PlantParams) -> np.ndarray:
    """:class:`PlantParams` as :func:`twin_step`'s parameter vector (``T_*`` layout)."""
    theta = _inertial_vector(p)
    robot = _pack_dynamics(p, theta, _ROBOT_LINKS)
    human = _pack_dynamics(p, theta, _HUMAN_LINKS)
    human[D_ARM:D_ARM + 3] = 0.0  # the armature is the robot's motors'
    tp = np.zeros(N_TPAR)
    tp[T_DR:T_DR + N_DYN], tp[T_DH:T_DH + N_DYN] = robot, human
    for off, v in ((T_BR, p.viscous_damping_nms), (T_BH, p.human_damping_nms), (T_KC, p.cuff_stiffness_nm_per_rad),
                   (T_BC, p.cuff_damping_nms), (T_KH, p.human_stiffness_nm_per_rad),
                   (T_REST, np.deg2rad(p.human_rest_deg)), (T_FRIC, p.coulomb_friction_nm),
                   (T_LO, p.joint_range_rad[:, 0]), (T_HI, p.joint_range_rad[:, 1])):
        tp[off:off + 3] = v
    M0 = np.empty((3, 3))
    mass_into_ws(robot, np.zeros(3), M0, np.empty((N_DWS, 3, 3)))
    tp[T_IW:T_IW + 3] = np.diag(np.linalg.inv(M0))
    tp[T_H] = p.substep_s
    tp[T_NSUB] = p.n_substeps
    tc = max(_FRICTION_TIMECONST_S, 2.0 * p.substep_s)
    tp[T_FB] = 2.0 / (_FRICTION_D * tc)
    tp[T_FR] = (1.0 - _FRICTION_D) / _FRICTION_D
    return tp


@njit(cache=True, nogil=True)
def _limit_impedance(r: float) -> float:
    """MuJoCo's impedance d(r) for a limit violated by |r| rad (solimp ``_LIMIT_SOLIMP``)."""
    dmin, dmax, width, mid, power = _LIMIT_SOLIMP
    x = abs(r) / width
    if x >= 1.0:
        return dmax
    if x <= mid:
        y = x ** power / mid ** (power - 1.0)
    else:
        y = 1.0 - (1.0 - x) ** power / (1.0 - mid) ** (power - 1.0)
    return dmin + y * (dmax - dmin)


@njit(cache=True, nogil=True)
def _inv3(M: np.ndarray, out: np.ndarray) -> None:
    """Inverse of a symmetric positive definite 3x3 ``M`` into ``out``."""
    c00 = M[1, 1] * M[2, 2] - M[1, 2] * M[2, 1]
    c01 = M[1, 2] * M[2, 0] - M[1, 0] * M[2, 2]
    c02 = M[1, 0] * M[2, 1] - M[1, 1] * M[2, 0]
    det = M[0, 0] * c00 + M[0, 1] * c01 + M[0, 2] * c02
    out[0, 0], out[1, 0], out[2, 0] = c00 / det, c01 / det, c02 / det
    out[0, 1] = (M[0, 2] * M[2, 1] - M[0, 1] * M[2, 2]) / det
    out[1, 1] = (M[0, 0] * M[2, 2] - M[0, 2] * M[2, 0]) / det
    out[2, 1] = (M[0, 1] * M[2, 0] - M[0, 0] * M[2, 1]) / det
    out[0, 2] = (M[0, 1] * M[1, 2] - M[0, 2] * M[1, 1]) / det
    out[1, 2] = (M[0, 2] * M[1, 0] - M[0, 0] * M[1, 2]) / det
    out[2, 2] = (M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]) / det


@njit(cache=True, nogil=True)
def _constraint_forces(tp: np.ndarray, q: np.ndarray, v: np.ndarray, Minv: np.ndarray, a_unc: np.ndarray,
                       ws: np.ndarray, frc: np.ndarray) -> None:
    """Friction loss and limit forces (3,) N*m on the robot joints at state q, v (rad, rad/s),
    unconstrained acceleration ``a_unc`` and inverse inertia ``Minv``: MuJoCo's soft
    constraints, the bounded quadratic program solved by projected Gauss-Seidel."""
    jn, sg, lo = ws[21], ws[22], ws[23]
    hi, aref, R = ws[24], ws[25], ws[26]
    f = ws[27]
    n = 0
    for j in range(3):  # friction loss, always present
        jn[n], sg[n], lo[n], hi[n] = j, 1.0, -tp[T_FRIC + j], tp[T_FRIC + j]
        aref[n] = -tp[T_FB] * v[j]
        R[n] = max(1e-15, tp[T_FR] * tp[T_IW + j])
        n += 1
    tcl = _LIMIT_TIMECONST_S
    dmax = _LIMIT_SOLIMP[1]
    for j in range(3):  # limits, when violated (MuJoCo's margin 0)
        r_lo, r_hi = q[j] - tp[T_LO + j], tp[T_HI + j] - q[j]
        if r_lo < 0.0 or r_hi < 0.0:
            s = 1.0 if r_lo < 0.0 else -1.0
            r = r_lo if r_lo < 0.0 else r_hi
            d = _limit_impedance(r)
            b = 2.0 / (dmax * tcl)
            k = d / (dmax * dmax * tcl * tcl * _LIMIT_DAMPRATIO * _LIMIT_DAMPRATIO)
            jn[n], sg[n], lo[n], hi[n] = j, s, 0.0, np.inf
            aref[n] = -b * s * v[j] - k * r
            R[n] = max(1e-15, (1.0 - d) / d * tp[T_IW + j])
            n += 1
    for i in range(n):
        f[i] = 0.0
    for _ in range(_PGS_SWEEPS):
        change = 0.0
        for i in range(n):
            ji = int(jn[i])
            acc = sg[i] * a_unc[ji] - aref[i] + R[i] * f[i]
            for k in range(n):
                acc += sg[i] * sg[k] * Minv[ji, int(jn[k])] * f[k]
            fi = min(max(f[i] - acc / (Minv[ji, ji] + R[i]), lo[i]), hi[i])
            change = max(change, abs(fi - f[i]))
            f[i] = fi
        if change < _PGS_TOL:
            break
    for j in range(3):
        frc[j] = 0.0
    for i in range(n):
        frc[int(jn[i])] += sg[i] * f[i]


@njit(cache=True, nogil=True)
def _solve6(H: np.ndarray, b: np.ndarray, x: np.ndarray) -> None:
    """x = H^-1 b for a symmetric positive definite 6x6 H, by Cholesky (H overwritten by its factor)."""
    for j in range(6):
        s = H[j, j]
        for k in range(j):
            s -= H[j, k] * H[j, k]
        H[j, j] = math.sqrt(s)
        for i in range(j + 1, 6):
            s = H[i, j]
            for k in range(j):
                s -= H[i, k] * H[j, k]
            H[i, j] = s / H[j, j]
    for i in range(6):
        s = b[i]
        for k in range(i):
            s -= H[i, k] * x[k]
        x[i] = s / H[i, i]
    for i in range(5, -1, -1):
        s = x[i]
        for k in range(i + 1, 6):
            s -= H[k, i] * x[k]
        x[i] = s / H[i, i]


@njit(cache=True, nogil=True)
def twin_step(tp: np.ndarray, qpos: np.ndarray, qvel: np.ndarray, ctrl: np.ndarray, qfrc: np.ndarray,
              ws: np.ndarray, dws: np.ndarray) -> None:
    """Advance the robot + arm (``qpos``, ``qvel`` (6,), robot joints then human joints, rad and
    rad/s, in place) by ``tp[T_NSUB]`` substeps with the motor torque ``ctrl`` (3,) and the
    applied torques ``qfrc`` (6,) N*m held. ``ws`` (N_TWS, 6) and ``dws`` (N_DWS, 3, 3) are scratch."""
    h = tp[T_H]
    par_r, par_h = tp[T_DR:T_DR + N_DYN], tp[T_DH:T_DH + N_DYN]
    Mr, Mh, Minv = ws[0:3, 0:3], ws[3:6, 0:3], ws[9:12, 0:3]
    H = ws[12:18]
    f, acc, bias = ws[18], ws[19], ws[20]
    a_unc, frc = ws[28, 0:3], ws[28, 3:6]
    for _ in range(int(tp[T_NSUB])):
        qr, qh, vr, vh = qpos[0:3], qpos[3:6], qvel[0:3], qvel[3:6]
        mass_into_ws(par_r, qr, Mr, dws)
        bias_into_ws(par_r, qr, vr, bias[0:3], dws)
        mass_into_ws(par_h, qh, Mh, dws)
        bias_into_ws(par_h, qh, vh, bias[3:6], dws)
        for j in range(3):
            fc = -tp[T_KC + j] * (qh[j] - qr[j]) - tp[T_BC + j] * (vh[j] - vr[j])  # cuff tendon force
            f[j] = ctrl[j] + qfrc[j] - fc - tp[T_BR + j] * vr[j] - bias[j]
            f[3 + j] = (qfrc[3 + j] + fc - tp[T_BH + j] * vh[j] - tp[T_KH + j] * (qh[j] - tp[T_REST + j])
                        - bias[3 + j])
        _inv3(Mr, Minv)
        for a in range(3):
            a_unc[a] = Minv[a, 0] * f[0] + Minv[a, 1] * f[1] + Minv[a, 2] * f[2]
        _constraint_forces(tp, qr, vr, Minv, a_unc, ws, frc)
        for a in range(6):
            for b in range(6):
                H[a, b] = 0.0
        for a in range(3):
            f[a] += frc[a]
            for b in range(3):
                H[a, b] = Mr[a, b]
                H[3 + a, 3 + b] = Mh[a, b]
            bc = h * tp[T_BC + a]
            H[a, a] += h * tp[T_BR + a] + bc
            H[3 + a, 3 + a] += h * tp[T_BH + a] + bc
            H[a, 3 + a] = -bc
            H[3 + a, a] = -bc
        _solve6(H, f, acc)
        for j in range(6):
            qvel[j] += h * acc[j]
            qpos[j] += h * qvel[j]


class TwinPlant(SimulatedArm):
    """:class:`~ewrehab.plant.mujoco_arm.SimulatedArm` integrated by :func:`twin_step` instead
    of MuJoCo: same parameters, inputs, outputs, noise and hardware imperfections as
    :class:`~ewrehab.plant.mujoco_arm.ArmPlant`, for studies and tuning."""

    def _physics_init(self) -> None:
        self._tp = pack_twin(self.params)
        self._qpos, self._qvel = np.zeros(6), np.zeros(6)
        self._ctrl, self._qfrc = np.zeros(3), np.zeros(6)
        self._tws = np.zeros((N_TWS, 6))
        self._dws = np.zeros((N_DWS, 3, 3))

    def _physics_reset(self, q: np.ndarray, q_human: np.ndarray) -> None:
        self._qpos[:3], self._qpos[3:] = q, q_human
        self._qvel[:] = 0.0
        self._ctrl[:] = 0.0
        self._qfrc[:] = 0.0

    def _physics_step(self) -> None:
        twin_step(self._tp, self._qpos, self._qvel, self._ctrl, self._qfrc, self._tws, self._dws)


#: The plants a simulated session can run on: MuJoCo (the reference, the default) or the twin.
PLANTS = {"mujoco": ArmPlant, "twin": TwinPlant}


def make_plant(params: PlantParams | None = None, seed: int = 0, plant_kind: str = "mujoco") -> SimulatedArm:
    """The simulated plant ``plant_kind`` (``"mujoco"`` or ``"twin"``) with ``params`` and noise ``seed``."""
    if plant_kind not in PLANTS:
        raise UserInputError(f"plant must be one of {', '.join(PLANTS)}, got {plant_kind!r}")
    return PLANTS[plant_kind](params, seed=seed)
