"""Rigid-body model of the robot with the patient's arm in it (cuff rigid): link and plant
parameters, and ``M(q) qdd + C(q, qd) qd + G(q) = tau`` as analytic numba kernels (C from
Christoffel symbols of M).

``true_model`` gives the plant's own dynamics; ``nominal_model`` the perturbed model a
controller is given. No MuJoCo here: the controllers use this module, the MuJoCo plant
(:mod:`ewrehab.plant.mujoco_arm`) builds its model from the same :class:`PlantParams`.
Joint order ``ewrehab.joints.JOINTS``; SI units throughout (kg, m, s, rad, N, N*m); degrees
only in ``*_deg`` parameters. See ``docs/plant.md``.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

import numpy as np
from numba import njit
from pydantic import Field, field_validator, model_validator

from ..errors import UserInputError
from ..joints import JOINTS
from ..validated import ValidatedModel
from ..sensing.force_torque import HandleGeometry
from .hardware import HardwareParams

HANDLE_RADIUS_M, HANDLE_LENGTH_M = 0.015, 0.10  # handle inertia: solid cylinder along sensor Z

Pos = Annotated[float, Field(gt=0.0)]
NonNeg = Annotated[float, Field(ge=0.0)]
Vec3 = tuple[float, float, float]
PosVec3 = tuple[Pos, Pos, Pos]
NonNegVec3 = tuple[NonNeg, NonNeg, NonNeg]


class LinkParams(ValidatedModel):
    """One rigid link: mass (kg), centre of mass in the link frame (m), principal moments of
    inertia about the centre of mass along the link axes (kg*m^2)."""

    mass_kg: float = Field(gt=0.0, le=50.0)
    com_m: Vec3 = (0.0, 0.0, 0.0)
    inertia_kgm2: PosVec3

    @field_validator("com_m")
    @classmethod
    def _com_near(cls, v: Vec3) -> Vec3:
        if math.hypot(*v) > 1.0:
            raise ValueError("centre of mass farther than 1 m from the joint (wrong units?)")
        return v

    @model_validator(mode="after")
    def _triangle(self) -> "LinkParams":
        a, b, c = self.inertia_kgm2
        if a > (b + c) * (1 + 1e-9) or b > (a + c) * (1 + 1e-9) or c > (a + b) * (1 + 1e-9):
            raise ValueError("principal moments violate the triangle inequality (not a rigid body)")
        return self


def _link(m: float, com: Vec3, inertia: Vec3) -> LinkParams:
    return LinkParams(mass_kg=m, com_m=com, inertia_kgm2=inertia)


#: Robot links (elbow link, wrist platform, radioulnar ring without the handle), see docs/plant.md.
ROBOT_LINKS = (
    _link(2.0, (0.0, 0.0, 0.13), (0.015, 0.015, 0.003)),
    _link(0.6, (0.0, 0.0, 0.01), (0.0012, 0.0012, 0.0015)),
    _link(0.4, (0.0, 0.0, 0.04), (0.0006, 0.0006, 0.0008)),
)
#: Human forearm (elbow frame, from O) and hand (radioulnar frame, from P): with h = 0.25 m
#: they give 0.077 about the elbow, 0.003 about the wrist, 0.0018 about the forearm axis.
HUMAN_FOREARM = _link(1.12, (0.0, 0.0, 0.11), (0.0216, 0.0216, 0.0012))
HUMAN_HAND = _link(0.42, (0.0, 0.0, 0.06), (0.001488, 0.001488, 0.0018))


class PlantParams(ValidatedModel):
    """Everything about the simulated robot, arm, cuff and sensor (SI; ``*_deg`` in degrees).

    Per-joint tuples are (elbow, wrist, radioulnar). ``torque_limit_nm`` saturates the joint
    torque command; ``armature = gear_ratio**2 * rotor_inertia_kgm2`` is the reflected rotor
    inertia. ``geometry`` places the platform (``h_m``), the sensor and handle (θ, n, m, handle
    mass) and gravity; its default mounts the sensor at θ = π/4 so that T(q) is regular at γ = 0.
    ``hardware`` adds encoders, actuation delay, drive and sensor drift (:func:`realistic_params`).
    """

    fs_hz: float = Field(1000.0, ge=50.0, le=20000.0)
    n_substeps: int = Field(2, ge=1, le=64)
    integrator: Literal["implicitfast", "implicit", "rk4", "euler"] = "implicitfast"
    geometry: HandleGeometry = Field(default_factory=lambda: HandleGeometry(theta_rad=math.pi / 4))
    robot_links: tuple[LinkParams, LinkParams, LinkParams] = ROBOT_LINKS
    human_forearm: LinkParams = HUMAN_FOREARM
    human_hand: LinkParams = HUMAN_HAND
    joint_range_deg: tuple[tuple[float, float], tuple[float, float], tuple[float, float]] = (
        (-100.0, 0.0),
        (-35.0, 35.0),
        (-85.0, 85.0),
    )
    coulomb_friction_nm: NonNegVec3 = (0.4, 0.15, 0.15)
    viscous_damping_nms: NonNegVec3 = (0.3, 0.05, 0.05)
    gear_ratio: PosVec3 = (100.0, 50.0, 50.0)
    rotor_inertia_kgm2: NonNegVec3 = (1.2e-5, 3.0e-6, 3.0e-6)
    torque_limit_nm: PosVec3 = (30.0, 8.0, 8.0)
    human_stiffness_nm_per_rad: NonNegVec3 = (2.0, 1.0, 0.5)
    human_damping_nms: NonNegVec3 = (0.2, 0.02, 0.02)
    human_rest_deg: Vec3 = (-70.0, 0.0, 0.0)
    cuff_stiffness_nm_per_rad: PosVec3 = (80.0, 6.0, 4.0)
    cuff_damping_nms: NonNegVec3 = (1.0, 0.05, 0.035)
    sensor_noise_n: float = Field(0.0, ge=0.0, le=100.0)
    sensor_bias_n: Vec3 = (0.0, 0.0, 0.0)
    sensor_resolution_n: float = Field(0.0, ge=0.0, le=100.0)
    #: sensor and actuator imperfections (encoders, actuation delay, drive, sensor drift); None: ideal
    hardware: HardwareParams | None = None

    @field_validator("joint_range_deg")
    @classmethod
    def _ranges(cls, v):
        for lo, hi in v:
            if not -360.0 <= lo < hi <= 360.0:
                raise ValueError(f"joint range ({lo}, {hi}) deg must satisfy -360 <= lo < hi <= 360")
        return v

    @property
    def dt(self) -> float:
        """Control period, s."""
        return 1.0 / self.fs_hz

    @property
    def substep_s(self) -> float:
        """MuJoCo timestep, s."""
        return self.dt / self.n_substeps

    @property
    def armature_kgm2(self) -> np.ndarray:
        """Reflected rotor inertia per joint, gear^2 * rotor inertia, kg*m^2."""
        return np.asarray(self.gear_ratio) ** 2 * np.asarray(self.rotor_inertia_kgm2)

    @property
    def joint_range_rad(self) -> np.ndarray:
        """(3, 2) mechanical limits, rad."""
        return np.deg2rad(np.asarray(self.joint_range_deg, dtype=float))


def realistic_params(**overrides: Any) -> PlantParams:
    """The default plant with the hardware imperfections on (the experiments' default): the
    drive and encoders of :class:`HardwareParams` and the force sensor of the virtual subject
    (0.05 N noise, 0.02 N resolution). ``overrides`` replace any field."""
    return PlantParams(**{"sensor_noise_n": 0.05, "sensor_resolution_n": 0.02, "hardware": HardwareParams(),
                          **overrides})


# --- the MuJoCo model --------------------------------------------------------------------------


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _handle_link(geom: HandleGeometry) -> tuple[float, np.ndarray, np.ndarray]:
    """Handle mass (kg), COM (m, sensor frame), principal inertia (kg*m^2, sensor axes)."""
    m = max(geom.handle_mass_kg, 1e-6)  # a massless handle still needs a COM for the composite
    r, L = HANDLE_RADIUS_M, HANDLE_LENGTH_M
    ixx = m * (3 * r * r + L * L) / 12.0
    return m, np.asarray(geom.handle_com_m, dtype=float), np.array([ixx, ixx, 0.5 * m * r * r])


def _sensor_pose(geom: HandleGeometry) -> tuple[np.ndarray, np.ndarray]:
    """Sensor frame in the radioulnar (ring) frame: position R'(θ)[0, n, m] (m) and quaternion."""
    th = geom.theta_rad
    pos = _rz(th) @ np.array([0.0, geom.n_m, geom.m_m])
    return pos, np.array([math.cos(th / 2), 0.0, 0.0, math.sin(th / 2)])


# --- rigid-body dynamics of robot + arm (cuff rigid) ---------------------------------------------

# Layout of the dynamics parameter vector: h (m), gravity (3, m/s^2), armature (3, kg m^2), then
# per level k = 0, 1, 2 (elbow link, platform, radioulnar ring): mass, COM (3, level frame),
# inertia about the COM (3x3 row-major, level frame).
D_H, D_G, D_ARM, D_LEVEL, D_LSIZE = 0, 1, 4, 7, 13
N_DYN = D_LEVEL + 3 * D_LSIZE


@njit(cache=True, nogil=True)
def _kinematics(par: np.ndarray, q: np.ndarray, R: np.ndarray, X: np.ndarray, Z: np.ndarray, P: np.ndarray) -> None:
    """Level rotations R (3,3,3), COM positions X (3,3), joint axes Z (3,3, rows) and platform
    origin P (3,) in {O} at q (rad)."""
    ca, sa = math.cos(q[0]), math.sin(q[0])
    cb, sb = math.cos(q[1]), math.sin(q[1])
    cg, sg = math.cos(q[2]), math.sin(q[2])
    # R1 = Rx(a); R2 = R1 Ry(b); R3 = R2 Rz(g)
    R[0, 0, 0], R[0, 0, 1], R[0, 0, 2] = 1.0, 0.0, 0.0
    R[0, 1, 0], R[0, 1, 1], R[0, 1, 2] = 0.0, ca, -sa
    R[0, 2, 0], R[0, 2, 1], R[0, 2, 2] = 0.0, sa, ca
    for r in range(3):
        x, y, z = R[0, r, 0], R[0, r, 1], R[0, r, 2]
        R[1, r, 0], R[1, r, 1], R[1, r, 2] = x * cb - z * sb, y, x * sb + z * cb
    for r in range(3):
        x, y, z = R[1, r, 0], R[1, r, 1], R[1, r, 2]
        R[2, r, 0], R[2, r, 1], R[2, r, 2] = x * cg + y * sg, -x * sg + y * cg, z
    h = par[D_H]
    for r in range(3):
        P[r] = h * R[0, r, 2]
        Z[0, r] = R[0, r, 0]  # X of {O}
        Z[1, r] = R[0, r, 1]  # Y of the platform = R1 e_y
        Z[2, r] = R[1, r, 2]  # forearm axis = R2 e_z
    for k in range(3):
        b = D_LEVEL + D_LSIZE * k
        for r in range(3):
            acc = 0.0 if k == 0 else P[r]
            for c in range(3):
                acc += R[k, r, c] * par[b + 1 + c]
            X[k, r] = acc


@njit(cache=True, nogil=True)
def _jac_col(Z: np.ndarray, X: np.ndarray, P: np.ndarray, k: int, j: int, out: np.ndarray) -> None:
    """Linear velocity of level k's COM per unit qd_j: z_j x (x_k - p_j), p_0 = O, p_1 = p_2 = P."""
    r0, r1, r2 = X[k, 0], X[k, 1], X[k, 2]
    if j > 0:
        r0, r1, r2 = r0 - P[0], r1 - P[1], r2 - P[2]
    out[0] = Z[j, 1] * r2 - Z[j, 2] * r1
    out[1] = Z[j, 2] * r0 - Z[j, 0] * r2
    out[2] = Z[j, 0] * r1 - Z[j, 1] * r0


# Scratch ``ws`` (N_DWS, 3, 3) of the ``*_into_ws`` dynamics kernels (``*_into`` allocate it): blocks
# 0-2 the level rotations R, 3 the COM positions X, 4 the joint axes Z, 5 the Jacobian columns J,
# 6 mass_into's W, row 7[0] the platform origin P, 7[1] coriolis_into's shifted q; 8-10 dM/dq,
# 11 and 12 M(q + h) and M(q - h) of coriolis_into.
_W_R, _W_X, _W_Z, _W_J, _W_W, _W_V, _W_D, _W_MP, _W_MM = 0, 3, 4, 5, 6, 7, 8, 11, 12
N_DWS = 13


@njit(cache=True, nogil=True)
def mass_into(par: np.ndarray, q: np.ndarray, M: np.ndarray) -> None:
    """Joint-space inertia M(q) (3, 3, kg*m^2) of the rigid robot + arm, armature included.
    :func:`mass_into_ws` with its scratch allocated."""
    mass_into_ws(par, q, M, np.empty((_W_D, 3, 3)))  # it uses the blocks before dM/dq only


@njit(cache=True, nogil=True)
def mass_into_ws(par: np.ndarray, q: np.ndarray, M: np.ndarray, ws: np.ndarray) -> None:
    """:func:`mass_into` with the scratch ``ws`` (N_DWS, 3, 3) passed in (no allocation)."""
    R = ws[_W_R:_W_R + 3]
    X = ws[_W_X]
    Z = ws[_W_Z]
    P = ws[_W_V, 0]
    J = ws[_W_J]
    W = ws[_W_W]
    _kinematics(par, q, R, X, Z, P)
    for a in range(3):
        for b in range(3):
            M[a, b] = 0.0
    for k in range(3):
        base = D_LEVEL + D_LSIZE * k
        m = par[base]
        for j in range(k + 1):
            _jac_col(Z, X, P, k, j, J[j])
        # W[j] = R_k I_c R_k^T z_j (the rotational part)
        for j in range(k + 1):
            t0 = R[k, 0, 0] * Z[j, 0] + R[k, 1, 0] * Z[j, 1] + R[k, 2, 0] * Z[j, 2]
            t1 = R[k, 0, 1] * Z[j, 0] + R[k, 1, 1] * Z[j, 1] + R[k, 2, 1] * Z[j, 2]
            t2 = R[k, 0, 2] * Z[j, 0] + R[k, 1, 2] * Z[j, 1] + R[k, 2, 2] * Z[j, 2]
            u0 = par[base + 4] * t0 + par[base + 5] * t1 + par[base + 6] * t2
            u1 = par[base + 7] * t0 + par[base + 8] * t1 + par[base + 9] * t2
            u2 = par[base + 10] * t0 + par[base + 11] * t1 + par[base + 12] * t2
            for r in range(3):
                W[j, r] = R[k, r, 0] * u0 + R[k, r, 1] * u1 + R[k, r, 2] * u2
        for a in range(k + 1):
            for b in range(a, k + 1):
                v = m * (J[a, 0] * J[b, 0] + J[a, 1] * J[b, 1] + J[a, 2] * J[b, 2])
                v += Z[a, 0] * W[b, 0] + Z[a, 1] * W[b, 1] + Z[a, 2] * W[b, 2]
                M[a, b] += v
    for a in range(3):
        M[a, a] += par[D_ARM + a]
        for b in range(a):
            M[a, b] = M[b, a]


@njit(cache=True, nogil=True)
def gravity_into(par: np.ndarray, q: np.ndarray, G: np.ndarray) -> None:
    """Gravity torque G(q) (3, N*m): the joint torques that hold the rigid robot + arm still.
    :func:`gravity_into_ws` with its scratch allocated."""
    gravity_into_ws(par, q, G, np.empty((_W_D, 3, 3)))  # it uses the blocks before dM/dq only


@njit(cache=True, nogil=True)
def gravity_into_ws(par: np.ndarray, q: np.ndarray, G: np.ndarray, ws: np.ndarray) -> None:
    """:func:`gravity_into` with the scratch ``ws`` (N_DWS, 3, 3) passed in (no allocation)."""
    X = ws[_W_X]
    Z = ws[_W_Z]
    P = ws[_W_V, 0]
    J = ws[_W_J, 0]
    _kinematics(par, q, ws[_W_R:_W_R + 3], X, Z, P)
    for j in range(3):
        acc = 0.0
        for k in range(j, 3):
            _jac_col(Z, X, P, k, j, J)
            m = par[D_LEVEL + D_LSIZE * k]
            acc -= m * (J[0] * par[D_G] + J[1] * par[D_G + 1] + J[2] * par[D_G + 2])
        G[j] = acc


_FD_STEP = 1e-5  # central-difference step for dM/dq, rad


@njit(cache=True, nogil=True)
def coriolis_into(par: np.ndarray, q: np.ndarray, qd: np.ndarray, C: np.ndarray) -> None:
    """Coriolis/centrifugal matrix C(q, qd) (3, 3, N*m*s) from the Christoffel symbols of M,
    ``C_kj = sum_i 1/2 (dM_kj/dq_i + dM_ki/dq_j - dM_ij/dq_k) qd_i``. dM/dq by central
    differences (step 1e-5 rad); dM/dalpha = 0 exactly (M does not depend on the elbow angle).
    :func:`coriolis_into_ws` with its scratch allocated."""
    coriolis_into_ws(par, q, qd, C, np.empty((N_DWS, 3, 3)))


@njit(cache=True, nogil=True)
def coriolis_into_ws(par: np.ndarray, q: np.ndarray, qd: np.ndarray, C: np.ndarray, ws: np.ndarray) -> None:
    """:func:`coriolis_into` with the scratch ``ws`` (N_DWS, 3, 3) passed in (no allocation)."""
    D = ws[_W_D:_W_D + 3]
    Mp = ws[_W_MP]
    Mm = ws[_W_MM]
    qq = ws[_W_V, 1]
    for a in range(3):
        for b in range(3):
            D[0, a, b] = 0.0
    for i in range(1, 3):
        for r in range(3):
            qq[r] = q[r]
        qq[i] = q[i] + _FD_STEP
        mass_into_ws(par, qq, Mp, ws)
        qq[i] = q[i] - _FD_STEP
        mass_into_ws(par, qq, Mm, ws)
        for a in range(3):
            for b in range(3):
                D[i, a, b] = (Mp[a, b] - Mm[a, b]) / (2.0 * _FD_STEP)
    for k in range(3):
        for j in range(3):
            acc = 0.0
            for i in range(3):
                acc += 0.5 * (D[i, k, j] + D[j, k, i] - D[k, i, j]) * qd[i]
            C[k, j] = acc


@njit(cache=True, nogil=True)
def _cross_into(a0: float, a1: float, a2: float, b: np.ndarray, out: np.ndarray) -> None:
    out[0] = a1 * b[2] - a2 * b[1]
    out[1] = a2 * b[0] - a0 * b[2]
    out[2] = a0 * b[1] - a1 * b[0]


@njit(cache=True, nogil=True)
def bias_into_ws(par: np.ndarray, q: np.ndarray, qd: np.ndarray, tau: np.ndarray, ws: np.ndarray) -> None:
    """``C(q, qd) qd + G(q)`` (3, N*m) exactly, by one recursive Newton-Euler pass at zero joint
    acceleration (what :func:`coriolis_into_ws` and :func:`gravity_into_ws` give, without the
    finite differences). ``ws`` (N_DWS, 3, 3) is scratch (blocks 0-8)."""
    R = ws[_W_R:_W_R + 3]
    X = ws[_W_X]
    Z = ws[_W_Z]
    P = ws[_W_V, 0]
    W = ws[_W_W]  # rows: omega, alpha, scratch
    F = ws[_W_J]  # rows: force on the COM of each level
    N = ws[_W_D]  # rows: moment about the COM of each level
    tmp = ws[_W_V, 1]
    _kinematics(par, q, R, X, Z, P)
    om, al, t = W[0], W[1], W[2]
    for r in range(3):
        om[r] = 0.0
        al[r] = 0.0
    # the platform origin P (fixed in level 0, alpha_0 = 0): a_P = w0 x (w0 x P)
    w0 = qd[0]
    aP0 = 0.0
    aP1 = -w0 * w0 * P[1]
    aP2 = -w0 * w0 * P[2]
    for k in range(3):
        # z_k' = omega_{k-1} x z_k; alpha_k += z_k' qd_k; omega_k += z_k qd_k
        _cross_into(om[0], om[1], om[2], Z[k], tmp)
        for r in range(3):
            al[r] += tmp[r] * qd[k]
            om[r] += Z[k, r] * qd[k]
        base = D_LEVEL + D_LSIZE * k
        m = par[base]
        r0, r1, r2 = X[k, 0], X[k, 1], X[k, 2]
        if k > 0:
            r0, r1, r2 = r0 - P[0], r1 - P[1], r2 - P[2]
        # a = a_o + alpha x r + omega x (omega x r)
        t[0], t[1], t[2] = r0, r1, r2
        _cross_into(om[0], om[1], om[2], t, tmp)
        c0 = al[1] * r2 - al[2] * r1 + om[1] * tmp[2] - om[2] * tmp[1]
        c1 = al[2] * r0 - al[0] * r2 + om[2] * tmp[0] - om[0] * tmp[2]
        c2 = al[0] * r1 - al[1] * r0 + om[0] * tmp[1] - om[1] * tmp[0]
        if k > 0:
            c0, c1, c2 = c0 + aP0, c1 + aP1, c2 + aP2
        F[k, 0] = m * (c0 - par[D_G])
        F[k, 1] = m * (c1 - par[D_G + 1])
        F[k, 2] = m * (c2 - par[D_G + 2])
        # N = I alpha + omega x I omega, I = R_k I_c R_k^T
        for v in range(2):
            src = al if v == 0 else om
            u0 = R[k, 0, 0] * src[0] + R[k, 1, 0] * src[1] + R[k, 2, 0] * src[2]
            u1 = R[k, 0, 1] * src[0] + R[k, 1, 1] * src[1] + R[k, 2, 1] * src[2]
            u2 = R[k, 0, 2] * src[0] + R[k, 1, 2] * src[1] + R[k, 2, 2] * src[2]
            i0 = par[base + 4] * u0 + par[base + 5] * u1 + par[base + 6] * u2
            i1 = par[base + 7] * u0 + par[base + 8] * u1 + par[base + 9] * u2
            i2 = par[base + 10] * u0 + par[base + 11] * u1 + par[base + 12] * u2
            for r in range(3):
                t[r] = R[k, r, 0] * i0 + R[k, r, 1] * i1 + R[k, r, 2] * i2
            if v == 0:
                for r in range(3):
                    N[k, r] = t[r]
            else:
                _cross_into(om[0], om[1], om[2], t, tmp)
                for r in range(3):
                    N[k, r] += tmp[r]
    J = W[2]
    for j in range(3):
        acc = 0.0
        for k in range(j, 3):
            _jac_col(Z, X, P, k, j, J)
            acc += J[0] * F[k, 0] + J[1] * F[k, 1] + J[2] * F[k, 2]
            acc += Z[j, 0] * N[k, 0] + Z[j, 1] * N[k, 1] + Z[j, 2] * N[k, 2]
        tau[j] = acc


# Inertial parameters perturbed by nominal_model, per link: mass, first moment m*c (3),
# principal inertia about the COM (3); then the armature (3).
_LINK_PARAMS = ("mass", "mc_x", "mc_y", "mc_z", "I_xx", "I_yy", "I_zz")
_LINK_NAMES = ("robot_elbow_link", "robot_platform", "robot_ring", "handle", "human_forearm", "human_hand")
_LINK_LEVEL = (0, 1, 2, 2, 0, 2)


def _inertial_vector(p: PlantParams) -> np.ndarray:
    """Per link (``_LINK_NAMES``): m, m*c (3), I (3); then armature (3). SI."""
    hm, hc, hi = _handle_link(p.geometry)
    links = [(lk.mass_kg, np.asarray(lk.com_m), np.asarray(lk.inertia_kgm2)) for lk in p.robot_links]
    links.append((hm, hc, hi))
    for lk in (p.human_forearm, p.human_hand):
        links.append((lk.mass_kg, np.asarray(lk.com_m), np.asarray(lk.inertia_kgm2)))
    rows = [np.concatenate(([m], m * c, i)) for m, c, i in links]
    return np.concatenate(rows + [p.armature_kgm2])


def _pack_dynamics(p: PlantParams, theta: np.ndarray, links: tuple[int, ...] | None = None) -> np.ndarray:
    """Composite per-level mass, COM and COM inertia (``D_*`` layout) from link parameters: of the
    links ``links`` (indices into ``_LINK_NAMES``; default all, the rigid-cuff model). A level
    without a link has zero mass, COM and inertia."""
    g = p.geometry
    pos_s, _ = _sensor_pose(g)
    R_s = _rz(g.theta_rad)
    par = np.zeros(N_DYN)
    par[D_H] = g.h_m
    par[D_G : D_G + 3] = g.gravity_o
    par[D_ARM : D_ARM + 3] = theta[-3:]
    mass = np.zeros(3)
    first = np.zeros((3, 3))
    inertia_o = np.zeros((3, 3, 3))  # about each level's origin, level frame
    for i, level in enumerate(_LINK_LEVEL):
        if links is not None and i not in links:
            continue
        row = theta[7 * i : 7 * i + 7]
        m, c, Ic = row[0], row[1:4] / row[0], np.diag(row[4:7])
        if _LINK_NAMES[i] == "handle":  # sensor frame -> ring frame
            c = pos_s + R_s @ c
            Ic = R_s @ Ic @ R_s.T
        mass[level] += m
        first[level] += m * c
        inertia_o[level] += Ic + m * (c @ c * np.eye(3) - np.outer(c, c))
    for k in range(3):
        m = mass[k]
        if m == 0.0:
            continue
        c = first[k] / m
        b = D_LEVEL + D_LSIZE * k
        par[b] = m
        par[b + 1 : b + 4] = c
        par[b + 4 : b + 13] = (inertia_o[k] - m * (c @ c * np.eye(3) - np.outer(c, c))).ravel()
    return par


def _vec3_in(x: Any, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise UserInputError(f"{name} must be a finite array of shape (3,), got {a.shape}")
    return np.ascontiguousarray(a)


class ArmDynamics:
    """Rigid-cuff dynamics ``M(q) qdd + C(q, qd) qd + G(q) = tau`` of robot + arm (a
    :class:`~ewrehab.control.types.DynamicsModel`).

    ``theta`` are the inertial parameters it uses (``parameter_names``: per link m (kg), m*c
    (kg*m), principal I (kg*m^2); then armature (kg*m^2)); ``scale`` = theta / true theta.
    Friction, the cuff's compliance and the human joints' passive stiffness are not in it.
    """

    def __init__(self, params: PlantParams | None = None, scale: np.ndarray | None = None) -> None:
        self.params = PlantParams() if params is None else params
        true = _inertial_vector(self.params)
        self.scale = np.ones_like(true) if scale is None else np.asarray(scale, dtype=float).copy()
        if self.scale.shape != true.shape or not np.all(self.scale > 0):
            raise UserInputError(f"scale must be {true.shape[0]} positive factors")
        self.theta = true * self.scale
        self._par = _pack_dynamics(self.params, self.theta)

    parameter_names = tuple(f"{ln}.{pn}" for ln in _LINK_NAMES for pn in _LINK_PARAMS) + tuple(
        f"armature.{j}" for j in JOINTS
    )

    def mass(self, q: np.ndarray) -> np.ndarray:
        """M(q), (3, 3) kg*m^2; q (3,) rad."""
        M = np.empty((3, 3))
        if not _mass_checked(self._par, _arg3(q, "q"), M):
            raise UserInputError("q must be finite")
        return M

    def coriolis(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """C(q, qd), (3, 3) N*m*s (Christoffel form, so dM/dt - 2C is skew-symmetric)."""
        C = np.empty((3, 3))
        if not _coriolis_checked(self._par, _arg3(q, "q"), _arg3(qd, "qd"), C):
            raise UserInputError("q and qd must be finite")
        return C

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """G(q), (3,) N*m."""
        G = np.empty(3)
        if not _gravity_checked(self._par, _arg3(q, "q"), G):
            raise UserInputError("q must be finite")
        return G


def _arg3(x: Any, name: str) -> np.ndarray:
    """x as a (3,) float64 array (no copy when it already is one)."""
    if type(x) is np.ndarray and x.dtype == np.float64 and x.shape == (3,):
        return x
    a = np.asarray(x, dtype=np.float64)
    if a.shape != (3,):
        raise UserInputError(f"{name} must have shape (3,), got {a.shape}")
    return a


@njit(cache=True, nogil=True)
def _finite3(x: np.ndarray) -> bool:
    return math.isfinite(x[0]) and math.isfinite(x[1]) and math.isfinite(x[2])


@njit(cache=True, nogil=True)
def _mass_checked(par: np.ndarray, q: np.ndarray, M: np.ndarray) -> bool:
    if not _finite3(q):
        return False
    mass_into(par, q, M)
    return True


@njit(cache=True, nogil=True)
def _coriolis_checked(par: np.ndarray, q: np.ndarray, qd: np.ndarray, C: np.ndarray) -> bool:
    if not (_finite3(q) and _finite3(qd)):
        return False
    coriolis_into(par, q, qd, C)
    return True


@njit(cache=True, nogil=True)
def _gravity_checked(par: np.ndarray, q: np.ndarray, G: np.ndarray) -> bool:
    if not _finite3(q):
        return False
    gravity_into(par, q, G)
    return True


def true_model(params: PlantParams | None = None) -> ArmDynamics:
    """The plant's own rigid-cuff dynamics (exact inertial parameters)."""
    return ArmDynamics(params)


#: Pose at which ``nominal_model(mode="lumped")`` sets the lumped errors: elbow at -62.5 deg
#: (the middle of the tracking range), wrist and forearm neutral, rad.
Q_LUMPED = np.array([math.radians(-62.5), 0.0, 0.0])


def _lumped_scale(params: PlantParams, error: float, seed: int, q_ref: np.ndarray) -> np.ndarray:
    """Factors that put each joint's inertia M_ii(q_ref) and the elbow and wrist gravity
    torques G_i(q_ref) off by exactly +-error (signs from ``default_rng(seed)``).

    One factor f per link level (all inertial parameters of its links) and one per armature:
    M and G are linear in them, so f_1 = f_2 sets the wrist gravity, f_0 then the elbow
    gravity, and the armatures the three inertias. The radioulnar gravity torque (0.007 N*m,
    from the handle's offset) follows the distal levels' factor.
    """
    signs = np.random.default_rng(seed).choice([-1.0, 1.0], 5)
    n = len(ArmDynamics.parameter_names)
    one = ArmDynamics(params)
    M1, G1 = np.diag(one.mass(q_ref)), one.gravity(q_ref)
    level = np.repeat(_LINK_LEVEL, 7)

    def part(k: int) -> tuple[np.ndarray, np.ndarray]:  # level k's share of diag M and G (linearity)
        sc = np.ones(n)
        sc[: level.size][level == k] = 2.0
        d = ArmDynamics(params, sc)
        return np.diag(d.mass(q_ref)) - M1, d.gravity(q_ref) - G1

    (m0, g0), (m1, g1), (m2, g2) = part(0), part(1), part(2)
    arm = params.armature_kgm2
    f12 = 1.0 + error * signs[3]
    f0 = ((1.0 + error * signs[4]) * G1[0] - f12 * (g1[0] + g2[0])) / g0[0]
    m_links = f0 * m0 + f12 * (m1 + m2)
    arm_new = (1.0 + error * signs[:3]) * M1 - m_links
    if f0 <= 0 or np.any(arm_new <= 0):
        raise UserInputError(f"error {error} is too large for lumped model errors on this plant")
    sc = np.where(level == 0, f0, f12)
    return np.concatenate([sc, arm_new / arm])


def nominal_model(
    error: float = 0.2,
    seed: int | None = 0,
    params: PlantParams | None = None,
    mode: Literal["random", "scale", "lumped"] = "random",
    q_ref: np.ndarray | None = None,
) -> ArmDynamics:
    """The controller's model: every inertial parameter of :func:`true_model` scaled.

    ``mode="random"``: each factor drawn independently, uniform in [1 - error, 1 + error], from
    ``numpy.random.default_rng(seed)`` (order of ``ArmDynamics.parameter_names``); the lumped
    quantities then err by much less than ``error`` (the factors average out).
    ``mode="scale"``: every factor is 1 + error (error may be negative), so M, C and G are all
    exactly (1 + error) times the truth.
    ``mode="lumped"``: each joint's inertia and the elbow and wrist gravity torques at ``q_ref``
    (default :data:`Q_LUMPED`) are off by exactly +-error, signs drawn from ``seed``.
    """
    if not (isinstance(error, (int, float)) and math.isfinite(error)):
        raise UserInputError(f"error must be a finite number, got {error!r}")
    n = len(ArmDynamics.parameter_names)
    p = PlantParams() if params is None else params
    if mode in ("random", "lumped"):
        if not 0.0 <= error < 1.0:
            raise UserInputError(f"error must lie in [0, 1) for mode={mode!r}, got {error}")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise UserInputError(f"seed must be a non-negative integer, got {seed!r}")
        if mode == "random":
            scale = 1.0 + np.random.default_rng(seed).uniform(-error, error, n)
        else:
            scale = _lumped_scale(p, error, int(seed), Q_LUMPED if q_ref is None else _vec3_in(q_ref, "q_ref"))
    elif mode == "scale":
        if not -1.0 < error <= 10.0:
            raise UserInputError(f"error must lie in (-1, 10] for mode='scale', got {error}")
        scale = np.full(n, 1.0 + error)
    else:
        raise UserInputError(f"mode must be 'random', 'scale' or 'lumped', got {mode!r}")
    return ArmDynamics(params, scale)
