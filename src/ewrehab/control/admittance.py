"""Admittance outer loop of Fig 8: interaction torque -> desired joint motion (θ_d, θ̇_d, θ̈_d).

Per joint, ``M_a θ̈_d + B_a θ̇_d + K_a (θ_d − θ_0) = τ_h'`` where τ_h' is the interaction torque
(N*m) after the intention deadband: 0 inside ±``deadband_nm``, ``τ_h − sign(τ_h)·deadband_nm``
outside (continuous). The ODE is discretised exactly for an input held over the period (ZOH,
matrix exponential of the augmented 3x3 system), so sampled step responses equal the analytic
solution. The new state is then limited, in this order, to: the acceleration window
``|θ̇' − θ̇| ≤ a_max dt``, ``|θ̇'| ≤ v_max``, and a braking curve that guarantees the joint can
still stop inside ``[q_min, q_max]`` at ``a_max``. When any limit acts, θ_d advances by the
trapezoid rule with the limited velocity and θ̈_d is the applied ``(θ̇' − θ̇)/dt``; otherwise
θ̈_d is the ODE's acceleration at the end of the period. The limited state *is* the filter
state, so nothing winds up at a limit: the joint rests on the limit with θ̇_d = 0 while
τ_h pushes outward and leaves it on the first sample the torque turns inward.

Variable damping (beyond the paper): the target ``B* = B_0 + B_extra·min(1, |ṙ|/rate_ref)``,
with ṙ the first-order low-pass (time constant ``lowpass_ms``) of the backward difference of
the deadbanded torque. B(t) follows B* at once when B* rises (attack) and relaxes toward it
with time constant ``release_ms`` when it falls. The slow release matters: the damping force
is B θ̇, so a quickly falling B injects a jerk −Ḃ θ̇_d / M_a just when θ̇_d is largest
(docs/control.md gives the numbers).

Structure (ros2_control style): :class:`AdmittanceRule` is the pure law (previous desired state
in, next one out); :class:`AdmittanceFilter` holds the state (and the damping schedule) and is a
``ReferenceSource`` of :mod:`.loop`. Both run the numba kernels below.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from pydantic import Field, model_validator

from ..errors import UserInputError
from ..validated import ValidatedModel
from .controllers import NonNegVec3, PosVec3, Vec3
from .types import Reference

# parameter columns (one row per joint)
P_M, P_B0, P_K, P_DB, P_QLO, P_QHI, P_VMAX, P_AMAX, P_BX, P_RATE, P_TLP, P_TREL = range(12)
N_PAR = 12
# state columns: desired q, qd, qdd; previous deadbanded torque, filtered rate, damping used;
# cache key (m, b, k, dt) and its ZOH coefficients (phi00, phi01, phi10, phi11, gam0, gam1)
S_Q, S_V, S_A, S_UPREV, S_RATE, S_B, S_KEY, S_PHI = 0, 1, 2, 3, 4, 5, 6, 10
N_ST = 16


def handle_deadband_nm(deadband_n: float = 2.0, lever_m: tuple[float, float, float] = (0.25, 0.075, 0.008)) -> tuple:
    """Per-joint torque deadband (N*m) equivalent to a handle-force deadband (N) at fixed levers (m).

    The default levers are the defaults of ``HandleGeometry``: h (elbow to the sensor), m and n
    (the sensor point's axial and radial offsets, which lever the wrist and radioulnar torques).
    """
    return tuple(float(deadband_n * x) for x in lever_m)


class VariableDampingParams(ValidatedModel):
    """Damping schedule: extra damping ``b_extra`` (N*m*s/rad) reached at a filtered torque rate
    of ``rate_ref_nm_s`` (N*m/s); ``lowpass_ms`` the rate filter's time constant (0 = none),
    ``release_ms`` the time constant of the fall back to B_0 (0 = instant).

    Defaults: ``b_extra`` = 3 x the default B_a; ``rate_ref`` = a 2 N*m (elbow) change in
    0.1 s, scaled for the smaller wrist and radioulnar torques.
    """

    b_extra: NonNegVec3 = (6.0, 2.4, 0.24)
    rate_ref_nm_s: PosVec3 = (20.0, 7.0, 0.7)
    lowpass_ms: float = Field(5.0, ge=0.0, le=1000.0)
    release_ms: float = Field(200.0, ge=0.0, le=10000.0)

    @model_validator(mode="after")
    def _bounded(self) -> "VariableDampingParams":
        if max(self.b_extra) > 1e3:
            raise ValueError("b_extra above 1e3 N*m*s/rad")
        return self


class AdmittanceParams(ValidatedModel):
    """Admittance model and limits, per joint (elbow, wrist, radioulnar). SI: kg*m^2, N*m*s/rad,
    N*m/rad, N*m, rad, rad/s, rad/s^2.

    Defaults: time constants M_a/B_a of 0.1, 0.06, 0.06 s, no spring (K_a = 0: the joint stays
    where the patient leaves it), and ``deadband_nm = 0`` because :class:`~.loop.CompliantLoop`
    already applies the 2 N handle deadband (use :func:`handle_deadband_nm` when driving the
    filter with raw joint torques).
    """

    m_a: PosVec3 = (0.2, 0.05, 0.005)
    b_a: NonNegVec3 = (2.0, 0.8, 0.08)
    k_a: NonNegVec3 = (0.0, 0.0, 0.0)
    deadband_nm: NonNegVec3 = (0.0, 0.0, 0.0)
    q_min: Vec3 = (-1.92, -1.05, -1.40)
    q_max: Vec3 = (0.17, 1.05, 1.40)
    v_max: PosVec3 = (2.0, 3.0, 3.0)
    a_max: PosVec3 = (20.0, 40.0, 40.0)
    variable_damping: VariableDampingParams | None = None

    @model_validator(mode="after")
    def _bounds(self) -> "AdmittanceParams":
        for name, hi in (("m_a", 100.0), ("b_a", 1e3), ("k_a", 1e4), ("deadband_nm", 100.0), ("v_max", 100.0),
                         ("a_max", 1e4)):
            if max(getattr(self, name)) > hi:
                raise ValueError(f"{name} = {getattr(self, name)} exceeds {hi:g}")
        for j in range(3):
            if not -2 * math.pi <= self.q_min[j] < self.q_max[j] <= 2 * math.pi:
                raise ValueError(f"joint {j}: need -2pi <= q_min < q_max <= 2pi, got {self.q_min[j]}, {self.q_max[j]}")
        return self

    def pack(self) -> np.ndarray:
        """Parameter table (3, N_PAR) for the kernels."""
        par = np.zeros((3, N_PAR))
        par[:, P_M], par[:, P_B0], par[:, P_K] = self.m_a, self.b_a, self.k_a
        par[:, P_DB], par[:, P_QLO], par[:, P_QHI] = self.deadband_nm, self.q_min, self.q_max
        par[:, P_VMAX], par[:, P_AMAX] = self.v_max, self.a_max
        vd = self.variable_damping
        if vd is not None:
            par[:, P_BX], par[:, P_RATE] = vd.b_extra, vd.rate_ref_nm_s
            par[:, P_TLP], par[:, P_TREL] = vd.lowpass_ms * 1e-3, vd.release_ms * 1e-3
        else:
            par[:, P_RATE] = 1.0
        return par


@njit(cache=True, nogil=True)
def zoh_coefficients(m: float, b: float, k: float, dt: float, out: np.ndarray) -> None:
    """Exact discretisation of ``m x'' + b x' + k x = u`` (u held over ``dt``):
    ``[x, v]' = Φ [x, v] + Γ u``; ``out`` = (Φ00, Φ01, Φ10, Φ11, Γ0, Γ1). Scaling and squaring
    of a degree-18 Taylor series of the augmented 3x3 exponential (any m > 0, b, k >= 0)."""
    Z = np.zeros((3, 3))
    Z[0, 1] = dt
    Z[1, 0] = -k / m * dt
    Z[1, 1] = -b / m * dt
    Z[1, 2] = dt / m
    nrm = max(abs(Z[0, 1]), abs(Z[1, 0]) + abs(Z[1, 1]) + abs(Z[1, 2]))
    s = 0
    while nrm > 0.25:
        nrm *= 0.5
        s += 1
    Z *= 0.5**s
    E = np.eye(3)
    for n in range(18, 0, -1):  # Horner: E = I + Z E / n
        E = np.eye(3) + (Z @ E) / n
    for _ in range(s):
        E = E @ E
    out[0], out[1], out[2], out[3], out[4], out[5] = E[0, 0], E[0, 1], E[1, 0], E[1, 1], E[0, 2], E[1, 2]


@njit(cache=True, nogil=True)
def deadband(tau: float, db: float) -> float:
    """0 inside ±db, tau − sign(tau)·db outside (continuous), N*m."""
    if tau > db:
        return tau - db
    if tau < -db:
        return tau + db
    return 0.0


@njit(cache=True, nogil=True)
def _brake_speed(d: float, a_max: float, dt: float) -> float:
    """Largest next velocity v' (>= 0) with v'^2/(2a) + v' dt <= d: one can still stop within d."""
    if d <= 0.0:
        return 0.0
    return a_max * (-dt + math.sqrt(dt * dt + 2.0 * d / a_max))


@njit(cache=True, nogil=True)
def joint_step(m: float, b: float, k: float, q_lo: float, q_hi: float, v_max: float, a_max: float,
               theta0: float, u: float, dt: float, st: np.ndarray) -> None:
    """Advance one joint's desired state ``st[S_Q], st[S_V], st[S_A]`` by ``dt`` under torque ``u``
    (already deadbanded) and damping ``b``; ZOH coefficients cached in ``st[S_KEY:]``."""
    if st[S_KEY] != m or st[S_KEY + 1] != b or st[S_KEY + 2] != k or st[S_KEY + 3] != dt:
        zoh_coefficients(m, b, k, dt, st[S_PHI:S_PHI + 6])
        st[S_KEY], st[S_KEY + 1], st[S_KEY + 2], st[S_KEY + 3] = m, b, k, dt
    q, v = st[S_Q], st[S_V]
    x = q - theta0
    x1 = st[S_PHI] * x + st[S_PHI + 1] * v + st[S_PHI + 4] * u
    v1 = st[S_PHI + 2] * x + st[S_PHI + 3] * v + st[S_PHI + 5] * u
    a_end = (u - b * v1 - k * x1) / m
    limited = False
    dv = a_max * dt
    if abs(a_end) > a_max or v1 > v + dv or v1 < v - dv:
        limited = True
        v1 = min(max(v1, v - dv), v + dv)
    if v1 > v_max or v1 < -v_max:
        limited = True
        v1 = min(max(v1, -v_max), v_max)
    # braking curve: after this step the joint must still be able to stop inside the limits
    vb_hi = _brake_speed(q_hi - q - 0.5 * v * dt, a_max, dt)
    vb_lo = -_brake_speed(q - q_lo + 0.5 * v * dt, a_max, dt)
    if v1 > vb_hi or v1 < vb_lo:
        limited = True
        v1 = min(max(v1, vb_lo), vb_hi)
    if limited:
        q1 = q + 0.5 * (v + v1) * dt
    else:
        q1 = theta0 + x1
    if q1 >= q_hi:  # last resort (round-off, or limits changed under a moving state)
        q1 = q_hi
        v1 = min(v1, 0.0)
        limited = True
    elif q1 <= q_lo:
        q1 = q_lo
        v1 = max(v1, 0.0)
        limited = True
    st[S_Q], st[S_V] = q1, v1
    st[S_A] = (v1 - v) / dt if limited else a_end


@njit(cache=True, nogil=True)
def damping_tick(b0: float, b_extra: float, rate_ref: float, t_lp: float, t_rel: float, u: float, dt: float,
                 st: np.ndarray) -> float:
    """Scheduled damping: target ``b0 + b_extra·min(1, |ṙ|/rate_ref)`` (ṙ = low-passed
    (u − u_prev)/dt), reached at once when rising, approached with time constant ``t_rel``
    when falling from the previous damping ``st[S_B]``."""
    r = (u - st[S_UPREV]) / dt
    st[S_RATE] += dt / (t_lp + dt) * (r - st[S_RATE])
    st[S_UPREV] = u
    if b_extra <= 0.0:
        return b0
    target = b0 + b_extra * min(1.0, abs(st[S_RATE]) / rate_ref)
    b = st[S_B]
    if target >= b:
        return target
    return b + dt / (t_rel + dt) * (target - b)


@njit(cache=True, nogil=True)
def admittance_tick(par: np.ndarray, st: np.ndarray, tau_h: np.ndarray, theta0: np.ndarray, dt: float,
                    out: np.ndarray) -> None:
    """One period for the three joints: ``out`` (3, 3) rows = θ_d, θ̇_d, θ̈_d."""
    for j in range(3):
        p = par[j]
        s = st[j]
        u = deadband(tau_h[j], p[P_DB])
        b = damping_tick(p[P_B0], p[P_BX], p[P_RATE], p[P_TLP], p[P_TREL], u, dt, s)
        s[S_B] = b
        joint_step(p[P_M], b, p[P_K], p[P_QLO], p[P_QHI], p[P_VMAX], p[P_AMAX], theta0[j], u, dt, s)
        out[0, j], out[1, j], out[2, j] = s[S_Q], s[S_V], s[S_A]


@njit(cache=True, nogil=True)
def admittance_block(par: np.ndarray, st: np.ndarray, tau_h: np.ndarray, theta0: np.ndarray, dt: float,
                     out: np.ndarray) -> None:
    """n periods: ``tau_h`` (n, 3) -> ``out`` (n, 3, 3) (θ_d, θ̇_d, θ̈_d per row)."""
    for i in range(tau_h.shape[0]):
        admittance_tick(par, st, tau_h[i], theta0, dt, out[i])


@njit(cache=True, nogil=True)
def rule_tick(par: np.ndarray, q: np.ndarray, qd: np.ndarray, tau_h: np.ndarray, theta0: np.ndarray,
              damping: np.ndarray, dt: float, out: np.ndarray) -> None:
    """Pure admittance step from desired (q, qd) with the given damping (3,); ``out`` (3, 3)."""
    s = np.zeros(N_ST)
    for j in range(3):
        p = par[j]
        s[:] = 0.0
        s[S_KEY] = np.nan
        s[S_Q], s[S_V] = q[j], qd[j]
        u = deadband(tau_h[j], p[P_DB])
        joint_step(p[P_M], damping[j], p[P_K], p[P_QLO], p[P_QHI], p[P_VMAX], p[P_AMAX], theta0[j], u, dt, s)
        out[0, j], out[1, j], out[2, j] = s[S_Q], s[S_V], s[S_A]


_F64 = np.dtype(np.float64)


def _check_dt(dt: float) -> float:
    dt = float(dt)
    if not 0.0 < dt <= 0.1:
        raise UserInputError(f"control period must be in (0, 0.1] s, got {dt}")
    return dt


def _vec3(x, name: str) -> np.ndarray:
    arr = np.ascontiguousarray(x, dtype=np.float64)
    if arr.shape != (3,):
        raise UserInputError(f"{name} must have shape (3,), got {arr.shape}")
    return arr


class AdmittanceRule:
    """The pure admittance law: ``update(state_d, tau_h, theta_0, dt) -> Reference``.

    ``state_d`` is the previous desired state (its ``qdd`` is not used), ``tau_h`` (3,) the raw
    interaction torque (the rule applies the deadband), ``theta_0`` (3,) the spring's rest angles.
    ``damping`` (3,) overrides B_a (the filter passes the scheduled B(t)); the rule itself has
    no memory, so the variable-damping schedule lives in :class:`AdmittanceFilter`.
    """

    def __init__(self, params: AdmittanceParams | None = None) -> None:
        self.params = AdmittanceParams() if params is None else params
        self._par = self.params.pack()

    def update(self, state_d: Reference, tau_h: np.ndarray, theta_0: np.ndarray, dt: float,
               damping: np.ndarray | None = None) -> Reference:
        out = np.empty((3, 3))
        b = self._par[:, P_B0] if damping is None else _vec3(damping, "damping")
        rule_tick(self._par, _vec3(state_d.q, "state_d.q"), _vec3(state_d.qd, "state_d.qd"), _vec3(tau_h, "tau_h"),
                  _vec3(theta_0, "theta_0"), np.ascontiguousarray(b, dtype=np.float64), _check_dt(dt), out)
        return Reference(out[0].copy(), out[1].copy(), out[2].copy())


class AdmittanceFilter:
    """Stateful admittance model (a ``ReferenceSource`` of :mod:`.loop`).

    ``reset(theta0)`` starts at rest at ``theta0`` (rad), which also becomes the spring's rest
    angles θ_0 (``anchor`` sets them separately); ``update(tau_h (3,) N*m, dt) -> Reference``;
    ``process_block(tau_h (n, 3), dt)`` runs n periods; ``set_params(new)`` swaps parameters
    without moving θ_d or θ̇_d. ``damping`` is the B used in the last period (N*m*s/rad).
    """

    def __init__(self, params: AdmittanceParams | None = None, theta0: np.ndarray | None = None) -> None:
        self.params = AdmittanceParams() if params is None else params
        self._par = self.params.pack()
        self._dt = math.nan  # the last control period that passed _check_dt
        self.reset(np.zeros(3) if theta0 is None else theta0)

    def reset(self, theta0: np.ndarray, anchor: np.ndarray | None = None) -> None:
        """Rest at ``theta0`` (rad, inside the limits); spring rest angles ``anchor`` (default theta0)."""
        q0 = _vec3(theta0, "theta0").copy()
        p = self._par
        if np.any(q0 < p[:, P_QLO]) or np.any(q0 > p[:, P_QHI]):
            raise UserInputError(f"start angles {q0.tolist()} rad lie outside the admittance limits")
        self.theta_0 = q0.copy() if anchor is None else _vec3(anchor, "anchor").copy()
        self._st = np.zeros((3, N_ST))
        self._st[:, S_Q] = q0
        self._st[:, S_KEY] = np.nan
        self._st[:, S_B] = p[:, P_B0]

    @property
    def damping(self) -> np.ndarray:
        return self._st[:, S_B].copy()

    @property
    def state(self) -> Reference:
        """Current desired state (copies)."""
        return Reference(self._st[:, S_Q].copy(), self._st[:, S_V].copy(), self._st[:, S_A].copy())

    def update(self, tau_h: np.ndarray, dt: float) -> Reference:
        if dt != self._dt:
            self._dt = _check_dt(dt)
        if not (type(tau_h) is np.ndarray and tau_h.dtype is _F64 and tau_h.shape == (3,)):
            tau_h = _vec3(tau_h, "tau_h")
        o = np.empty((3, 3))  # fresh each period: the Reference's arrays are the caller's to keep
        admittance_tick(self._par, self._st, tau_h, self.theta_0, self._dt, o)
        return Reference(o[0], o[1], o[2])

    def process_block(self, tau_h: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """n periods; returns θ_d, θ̇_d, θ̈_d, each (n, 3)."""
        tau = np.ascontiguousarray(tau_h, dtype=np.float64)
        if tau.ndim != 2 or tau.shape[1] != 3:
            raise UserInputError(f"tau_h must have shape (n, 3), got {tau.shape}")
        out = np.empty((len(tau), 3, 3))
        admittance_block(self._par, self._st, tau, self.theta_0, _check_dt(dt), out)
        return out[:, 0].copy(), out[:, 1].copy(), out[:, 2].copy()

    def set_params(self, new: AdmittanceParams) -> None:
        """Bump-free parameter change: θ_d and θ̇_d carry over, only future dynamics change.

        A state outside new limits is projected onto them (θ_d clipped; θ̇_d clipped to v_max and
        zeroed if it points out of a limit it sits on) -- a one-off jump the user asked for.
        """
        self.params = new
        self._par = new.pack()
        p, st = self._par, self._st
        st[:, S_Q] = np.clip(st[:, S_Q], p[:, P_QLO], p[:, P_QHI])
        st[:, S_V] = np.clip(st[:, S_V], -p[:, P_VMAX], p[:, P_VMAX])
        st[:, S_V] = np.where((st[:, S_Q] >= p[:, P_QHI]) & (st[:, S_V] > 0), 0.0, st[:, S_V])
        st[:, S_V] = np.where((st[:, S_Q] <= p[:, P_QLO]) & (st[:, S_V] < 0), 0.0, st[:, S_V])


class VariableDampingAdmittance(AdmittanceFilter):
    """:class:`AdmittanceFilter` with the damping schedule switched on (default
    :class:`VariableDampingParams` if ``params`` has none)."""

    def __init__(self, params: AdmittanceParams | None = None, theta0: np.ndarray | None = None) -> None:
        params = AdmittanceParams() if params is None else params
        if params.variable_damping is None:
            params = params.model_copy(update={"variable_damping": VariableDampingParams()})
        super().__init__(params, theta0)
