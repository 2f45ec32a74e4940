"""Handle force -> elbow, wrist and radioulnar torques (paper section 2.1, Eqs 1-13).

Frames (SI throughout): {O} is fixed, its X axis is the elbow axis through O. The moving
platform P sits at ``O P = Rx(alpha) [0, 0, h]`` (Eq 1) with pose ``R_P = Rx(alpha) Ry(beta)``
(Eq 2). The handle turns about the forearm axis (Z of {P}) by the radioulnar angle gamma, and
the sensor is mounted turned by theta about the same axis (Eq 4), so the sensor pose in {O} is
``R_S = Rx(alpha) Ry(beta) Rz(gamma) R'(theta)`` and the sensor origin P' sits at
``R_P Rz(gamma) R'(theta) [0, n, m]`` from P (Eq 5 carried round by gamma).

A sensor-frame force f acting at P' gives the torque about an axis ``a`` through a point A as
``a . ((P' - A) x R_S f)``, i.e. the vector form of Eqs 9-10. The map is linear,
``tau = T(q) f`` with rows (elbow about X of {O} through O, wrist about Y of {P} through P,
radioulnar about the sensor Z axis, parallel to the forearm, through P). Derivation and the
corrections to the printed Eqs 11-13 are in ``docs/force_torque.md``.

Forces in N, lengths in m, angles in rad, torques in N*m. Joint angles ``q = (alpha, beta,
gamma)``. The sensor reading is the force the handle applies to the sensor, so an unloaded
handle reads its own weight ``R_S^T m_h g`` plus the sensor bias.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
from numba import njit
from pydantic import Field, field_validator

from ..arrays import as_float
from ..errors import UserInputError
from ..validated import ValidatedModel

__all__ = [
    "HandleGeometry",
    "pack_params",
    "force_torque_tick",
    "force_torque_block",
    "pose_into",
    "torque_matrix",
    "joint_torques",
    "joint_torques_batch",
    "sensor_force_for_torques",
    "elbow_lever_m",
    "sensor_rotation",
    "handle_weight_in_sensor",
    "ForceTorqueConverter",
    "forces_to_torques",
]

_MAX_LENGTH_M = 2.0  # larger values are almost surely millimetres passed as metres
_MAX_VEC = 100.0  # bound on |handle_com_m| (m) and |gravity_o| (m/s^2)


def _vec3(v: Any, name: str, max_norm: float) -> tuple[float, float, float]:
    arr = np.asarray(v, dtype=np.float64)
    if arr.shape != (3,):
        raise ValueError(f"{name} must be a 3-vector, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite")
    if float(np.linalg.norm(arr)) > max_norm:
        raise ValueError(f"{name} has norm {np.linalg.norm(arr):g} > {max_norm:g} (wrong units?)")
    return (float(arr[0]), float(arr[1]), float(arr[2]))


class HandleGeometry(ValidatedModel):
    """Handle / sensor geometry (SI). Frozen; invalid values raise :class:`UserInputError`.

    ``gravity_o`` is gravity in {O}: the default (0, 0, -9.81) m/s^2 takes Z of {O} as up, so
    the forearm is vertical at alpha = 0 and horizontal (along +Y of {O}) at alpha = -pi/2;
    the paper's elbow trials run alpha from -80 to -45 deg, i.e. flexing up from near
    horizontal. ``handle_com_m`` (sensor frame) is recorded for the robot's gravity model: a
    3-axis force reading does not depend on where the handle's weight acts.
    """

    #: O to P along the forearm (set by the elastic prismatic pair), m.
    h_m: float = Field(0.25, gt=0.0, le=_MAX_LENGTH_M)
    #: Radial offset of P' from the forearm axis, m.
    n_m: float = Field(0.008, gt=0.0, le=_MAX_LENGTH_M)
    #: Axial offset of P' from P along the forearm, m.
    m_m: float = Field(0.075, gt=0.0, le=_MAX_LENGTH_M)
    #: Sensor mounting angle about Z of {P} (Eq 4), rad.
    theta_rad: float = Field(0.0, ge=-2 * math.pi, le=2 * math.pi)
    #: Mass carried by the sensor (handle), kg.
    handle_mass_kg: float = Field(0.15, ge=0.0, le=20.0)
    #: Handle centre of mass in the sensor frame, m.
    handle_com_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    #: Gravity in {O}, m/s^2.
    gravity_o: tuple[float, float, float] = (0.0, 0.0, -9.81)

    @field_validator("handle_com_m", mode="before")
    @classmethod
    def _check_com(cls, v: Any) -> tuple[float, float, float]:
        return _vec3(v, "handle_com_m", _MAX_VEC)

    @field_validator("gravity_o", mode="before")
    @classmethod
    def _check_gravity(cls, v: Any) -> tuple[float, float, float]:
        return _vec3(v, "gravity_o", _MAX_VEC)


# Layout of the flat parameter vector read by the kernels.
P_H, P_N, P_M, P_THETA = 0, 1, 2, 3
P_BIAS = slice(4, 7)  # sensor bias, sensor frame, N
P_WEIGHT = slice(7, 10)  # handle weight m_h * g in {O}, N
N_PARAMS = 10


def _as_geometry(geom: HandleGeometry | Mapping[str, Any] | None) -> HandleGeometry:
    if geom is None:
        return HandleGeometry()
    if isinstance(geom, HandleGeometry):
        return geom
    if isinstance(geom, Mapping):
        return HandleGeometry(**geom)
    raise UserInputError(f"geometry must be a HandleGeometry or a mapping, got {type(geom).__name__}")


def _vec(x: Any, name: str) -> np.ndarray:
    arr = as_float(x, name)
    if arr.shape != (3,):
        raise UserInputError(f"{name} must have shape (3,), got {arr.shape}")
    return np.ascontiguousarray(arr)


def _rows(x: Any, n: int | None, name: str) -> np.ndarray:
    """(n, 3) float64 rows; a (3,) vector is repeated when ``n`` is given."""
    arr = as_float(x, name)
    if arr.shape == (3,) and n is not None:
        arr = np.broadcast_to(arr, (n, 3))
    if arr.ndim != 2 or arr.shape[1] != 3 or (n is not None and arr.shape[0] != n):
        want = "(n, 3)" if n is None else f"({n}, 3) or (3,)"
        raise UserInputError(f"{name} must have shape {want}, got {arr.shape}")
    return np.ascontiguousarray(arr)


def _pack(geom: HandleGeometry, bias: np.ndarray, weight_o: np.ndarray) -> np.ndarray:
    p = np.empty(N_PARAMS)
    p[P_H], p[P_N], p[P_M], p[P_THETA] = geom.h_m, geom.n_m, geom.m_m, geom.theta_rad
    p[P_BIAS] = bias
    p[P_WEIGHT] = weight_o
    return p


def pack_params(geom: HandleGeometry, bias: np.ndarray | None = None) -> np.ndarray:
    """Flat float64 params for :func:`force_torque_tick`: h, n, m (m), theta (rad),
    sensor bias (3, N, sensor frame), handle weight m_h*g (3, N, in {O})."""
    geom = _as_geometry(geom)
    b = np.zeros(3) if bias is None else _vec(bias, "bias")
    if not np.all(np.isfinite(b)):
        raise UserInputError("bias must be finite")
    return _pack(geom, b, geom.handle_mass_kg * np.asarray(geom.gravity_o))


@njit(cache=True, nogil=True, inline="always")
def _axis_row(
    T: np.ndarray, k: int, RS: np.ndarray, a0: float, a1: float, a2: float, r0: float, r1: float, r2: float
) -> None:
    """T[k] = R_S^T (a x r): the sensor-frame row whose dot with f is a . (r x R_S f)."""
    c0, c1, c2 = a1 * r2 - a2 * r1, a2 * r0 - a0 * r2, a0 * r1 - a1 * r0
    for j in range(3):
        T[k, j] = c0 * RS[0, j] + c1 * RS[1, j] + c2 * RS[2, j]


@njit(cache=True, nogil=True)
def pose_into(params: np.ndarray, q: np.ndarray, T: np.ndarray, RS: np.ndarray, opp: np.ndarray) -> None:
    """Fill the torque matrix T (3,3), sensor rotation R_S (3,3) and O->P' (3,) at q (rad).

    Vector form of Eqs 1-10: the row for a joint with unit axis a through point A is
    ``R_S^T (a x (P' - A))``, since ``a . (r x F) = F . (a x r)`` and ``F = R_S f``.
    """
    h, n, m, theta = params[0], params[1], params[2], params[3]
    ca, sa = math.cos(q[0]), math.sin(q[0])
    cb, sb = math.cos(q[1]), math.sin(q[1])
    phi = q[2] + theta  # Rz(gamma) R'(theta) = Rz(gamma + theta)
    cp, sp = math.cos(phi), math.sin(phi)
    # Columns of R_P = Rx(alpha) Ry(beta) (Eq 2); R_S = R_P Rz(phi).
    px0, px1, px2 = cb, sa * sb, -ca * sb
    py0, py1, py2 = 0.0, ca, sa
    pz0, pz1, pz2 = sb, -sa * cb, ca * cb
    RS[0, 0], RS[1, 0], RS[2, 0] = cp * px0 + sp * py0, cp * px1 + sp * py1, cp * px2 + sp * py2
    RS[0, 1], RS[1, 1], RS[2, 1] = -sp * px0 + cp * py0, -sp * px1 + cp * py1, -sp * px2 + cp * py2
    RS[0, 2], RS[1, 2], RS[2, 2] = pz0, pz1, pz2
    # P -> P' = R_S [0, n, m] (Eq 5 carried round by gamma); O -> P (Eq 1); O -> P' (Eq 7).
    d0 = n * RS[0, 1] + m * RS[0, 2]
    d1 = n * RS[1, 1] + m * RS[1, 2]
    d2 = n * RS[2, 1] + m * RS[2, 2]
    opp[0], opp[1], opp[2] = d0, -h * sa + d1, h * ca + d2
    # Elbow: X of {O} through O (Eq 9). Wrist: Y of {P} through P (Eq 10).
    # Radioulnar: Z of the sensor (parallel to the forearm) through P (Eq 13).
    _axis_row(T, 0, RS, 1.0, 0.0, 0.0, opp[0], opp[1], opp[2])
    _axis_row(T, 1, RS, py0, py1, py2, d0, d1, d2)
    _axis_row(T, 2, RS, pz0, pz1, pz2, d0, d1, d2)


@njit(cache=True, nogil=True)
def force_torque_tick(params: np.ndarray, f: np.ndarray, q: np.ndarray, out: np.ndarray) -> None:
    """One sample: raw sensor force f (3, N) at joint angles q (3, rad) -> joint torques in
    ``out`` (3, N*m: elbow, wrist, radioulnar), after removing the tare bias and the handle
    weight seen in the sensor frame at this pose."""
    T = np.empty((3, 3))
    RS = np.empty((3, 3))
    opp = np.empty(3)
    pose_into(params, q, T, RS, opp)
    # Compensated force: reading - bias - R_S^T (m_h g).
    f0 = f[0] - params[4] - (RS[0, 0] * params[7] + RS[1, 0] * params[8] + RS[2, 0] * params[9])
    f1 = f[1] - params[5] - (RS[0, 1] * params[7] + RS[1, 1] * params[8] + RS[2, 1] * params[9])
    f2 = f[2] - params[6] - (RS[0, 2] * params[7] + RS[1, 2] * params[8] + RS[2, 2] * params[9])
    for k in range(3):
        out[k] = T[k, 0] * f0 + T[k, 1] * f1 + T[k, 2] * f2


@njit(cache=True, nogil=True)
def force_torque_block(params: np.ndarray, F: np.ndarray, Q: np.ndarray, out: np.ndarray) -> None:
    """:func:`force_torque_tick` over rows of F (n, 3, N) and Q (n, 3, rad) into out (n, 3)."""
    for i in range(F.shape[0]):
        force_torque_tick(params, F[i], Q[i], out[i])


def _pose(q: Any, geom: HandleGeometry) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    T = np.empty((3, 3))
    RS = np.empty((3, 3))
    opp = np.empty(3)
    pose_into(_pack(_as_geometry(geom), np.zeros(3), np.zeros(3)), _vec(q, "q"), T, RS, opp)
    return T, RS, opp


def torque_matrix(q: np.ndarray, geom: HandleGeometry) -> np.ndarray:
    """(3, 3) matrix T with tau = T @ f_sensor (N -> N*m); rows elbow, wrist, radioulnar; q in rad."""
    return _pose(q, geom)[0]


def sensor_rotation(q: np.ndarray, geom: HandleGeometry) -> np.ndarray:
    """Sensor orientation R_S in {O}, (3, 3): a sensor-frame vector v is R_S @ v in {O}."""
    return _pose(q, geom)[1]


def handle_weight_in_sensor(q: np.ndarray, geom: HandleGeometry) -> np.ndarray:
    """What an unloaded, unbiased sensor reads at q (rad): the handle weight R_S^T m_h g, N."""
    geom = _as_geometry(geom)
    return sensor_rotation(q, geom).T @ (geom.handle_mass_kg * np.asarray(geom.gravity_o))


def joint_torques(f_sensor: np.ndarray, q: np.ndarray, geom: HandleGeometry) -> np.ndarray:
    """Torques (3, N*m) of a sensor-frame force (3, N) acting at P', joint angles q (rad).

    Pure map: no tare or weight compensation (see :class:`ForceTorqueConverter`).
    """
    return torque_matrix(q, geom) @ _vec(f_sensor, "f_sensor")


def joint_torques_batch(F: np.ndarray, Q: np.ndarray, geom: HandleGeometry) -> np.ndarray:
    """Rows of :func:`joint_torques`: F (n, 3, N), Q (n, 3) or (3,) rad -> (n, 3) N*m."""
    F2 = _rows(F, None, "F")
    Q2 = _rows(Q, F2.shape[0], "Q")
    out = np.empty_like(F2)
    force_torque_block(_pack(_as_geometry(geom), np.zeros(3), np.zeros(3)), F2, Q2, out)
    return out


def sensor_force_for_torques(
    tau: np.ndarray, q: np.ndarray, geom: HandleGeometry, rcond: float | None = None
) -> np.ndarray:
    """Sensor-frame force (3, N) at P' producing torques tau (3, N*m) at q (rad).

    Solves T f = tau; where T is singular (gamma + theta a multiple of pi/2: the wrist and
    radioulnar torques are then both set by one force component) this is the minimum-norm
    least-squares force. ``rcond`` is passed to :func:`numpy.linalg.lstsq`.
    """
    T = torque_matrix(q, geom)
    return np.linalg.lstsq(T, _vec(tau, "tau"), rcond=rcond)[0]


def elbow_lever_m(q: np.ndarray, geom: HandleGeometry) -> float:
    """Distance (m) from the elbow axis (X of {O}) to P', in the plane normal to that axis."""
    opp = _pose(q, geom)[2]
    return float(math.hypot(opp[1], opp[2]))


class ForceTorqueConverter:
    """Streaming raw sensor force -> joint torques with tare and handle-weight compensation.

    ``tare`` zeroes the sensor at rest; ``step`` takes one sample (f (3,) N, q (3,) rad),
    ``process_block`` n samples; both run :func:`force_torque_tick`. The only state is the
    tare bias ``bias_`` (sensor frame, N); ``reset`` clears it.
    """

    def __init__(self, geom: HandleGeometry | Mapping[str, Any] | None = None) -> None:
        self.geom = _as_geometry(geom)
        self.reset()

    def reset(self) -> None:
        """Forget the tare (bias zero)."""
        self._set_bias(np.zeros(3))

    def _set_bias(self, bias: np.ndarray) -> None:
        self._params = pack_params(self.geom, bias)

    @property
    def bias_(self) -> np.ndarray:
        """Tare bias in the sensor frame, N."""
        return self._params[P_BIAS].copy()

    def tare(self, f_rest_samples: np.ndarray, q_rest: np.ndarray) -> ForceTorqueConverter:
        """Zero at rest from an unloaded handle: f_rest_samples (n, 3) or (3,) N at q_rest
        (n, 3) or (3,) rad; bias_ = mean(f - handle weight in the sensor frame). Returns self."""
        F = as_float(f_rest_samples, "f_rest_samples")
        F = _rows(F.reshape(1, 3) if F.shape == (3,) else F, None, "f_rest_samples")
        if F.shape[0] == 0:
            raise UserInputError("tare needs at least one rest sample")
        Q = _rows(q_rest, F.shape[0], "q_rest")
        if not (np.all(np.isfinite(F)) and np.all(np.isfinite(Q))):
            raise UserInputError("tare samples must be finite")
        weight_o = self._params[P_WEIGHT]
        RS = np.empty((3, 3))
        T = np.empty((3, 3))
        opp = np.empty(3)
        acc = np.zeros(3)
        for i in range(F.shape[0]):
            pose_into(self._params, Q[i], T, RS, opp)
            acc += F[i] - RS.T @ weight_o
        self._set_bias(acc / F.shape[0])
        return self

    def step(self, f: np.ndarray, q: np.ndarray) -> np.ndarray:
        """One raw sample f (3,) N at q (3,) rad -> torques (3,) N*m."""
        out = np.empty(3)
        force_torque_tick(self._params, _vec(f, "f"), _vec(q, "q"), out)
        return out

    def process_block(self, F: np.ndarray, Q: np.ndarray) -> np.ndarray:
        """Raw samples F (n, 3) N at Q (n, 3) or (3,) rad -> torques (n, 3) N*m."""
        F2 = _rows(F, None, "F")
        Q2 = _rows(Q, F2.shape[0], "Q")
        out = np.empty_like(F2)
        force_torque_block(self._params, F2, Q2, out)
        return out


def forces_to_torques(
    F: np.ndarray, Q: np.ndarray, geom: HandleGeometry, bias: np.ndarray | None = None
) -> np.ndarray:
    """Batch form: raw forces F (n, 3) N at Q (n, 3) rad -> torques (n, 3) N*m, removing
    ``bias`` (3, N, sensor frame; zero if None) and the handle weight."""
    conv = ForceTorqueConverter(geom)
    if bias is not None:
        conv._set_bias(_vec(bias, "bias"))
    return conv.process_block(F, Q)
