"""A small analytic 3-DOF rigid model of the arm + robot (elbow α, wrist β, radioulnar γ) that
satisfies :class:`~ewrehab.control.types.DynamicsModel`, and a fixed-step closed-loop simulator.

It is the truth and the nominal model of the controller tests and the Lyapunov check; it is
not the MuJoCo plant. The model is linear in the parameter vector Θ (8,), so the Eq 21
regressor Y with M a + C v + G = Y Θ is exact::

    M(q) = [[I_e + c_ee cos²β,  c_ew cos β,        0  ],
            [c_ew cos β,        I_w + c_wr sin²γ,  0  ],
            [0,                 0,                 I_r]]          kg*m^2
    C(q, q̇)  from the Christoffel symbols of M, so Ṁ − 2C is skew-symmetric
    G(q) = ∂U/∂q = [−g_e sin α − g_w sin α cos β,  −g_w cos α sin β,  0]     N*m

Angles follow :class:`~ewrehab.sensing.force_torque.HandleGeometry`: α = 0 is the forearm
vertical and α = −π/2 horizontal, so the elbow gravity torque is −m g l sin α (= m g l cos α'
with α' = α + π/2 measured from the horizontal); g_e = g(m_f l_f + m_h L), g_w = g m_h l_h in N*m.
The potential is U = g_e cos α + g_w cos α cos β (heights of the forearm and hand centres of
mass). The hand's centre of mass lies on the forearm axis, so the radioulnar joint carries no
gravity torque.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
from numba import njit
from pydantic import Field, model_validator

from ..validated import ValidatedModel
from .types import Controller, JointState, Reference

THETA_NAMES = ("i_elbow", "c_elbow_wrist", "c_ew", "i_wrist", "c_wrist_radioulnar", "i_radioulnar",
               "g_elbow", "g_wrist")


class RigidArmParams(ValidatedModel):
    """Parameters Θ of the rigid model (kg*m^2 for inertias, N*m for the gravity terms)."""

    i_elbow: float = Field(0.2, gt=0.0, le=10.0)
    c_elbow_wrist: float = Field(0.01, ge=0.0, le=10.0)
    c_ew: float = Field(0.004, ge=0.0, le=10.0)
    i_wrist: float = Field(0.01, gt=0.0, le=10.0)
    c_wrist_radioulnar: float = Field(0.002, ge=0.0, le=10.0)
    i_radioulnar: float = Field(0.005, gt=0.0, le=10.0)
    g_elbow: float = Field(1.5, ge=0.0, le=100.0)
    g_wrist: float = Field(0.25, ge=0.0, le=100.0)

    @model_validator(mode="after")
    def _positive_definite(self) -> "RigidArmParams":
        # the smallest det of the 2x2 elbow-wrist block over q is I_e I_w - c_ew^2 (cos β = ±1, sin γ = 0)
        if self.i_elbow * self.i_wrist <= self.c_ew**2:
            raise ValueError("i_elbow * i_wrist must exceed c_ew^2 (M(q) positive definite)")
        return self

    def theta(self) -> np.ndarray:
        """Θ as an (8,) vector in :data:`THETA_NAMES` order."""
        return np.array([getattr(self, n) for n in THETA_NAMES])


@njit(cache=True, nogil=True)
def rigid_terms(th: np.ndarray, q: np.ndarray, qd: np.ndarray, M: np.ndarray, C: np.ndarray, G: np.ndarray) -> None:
    """Fill M (3, 3), C (3, 3), G (3,) at (q, q̇) for parameters Θ ``th`` (8,)."""
    sa, ca = np.sin(q[0]), np.cos(q[0])
    sb, cb = np.sin(q[1]), np.cos(q[1])
    sg, cg = np.sin(q[2]), np.cos(q[2])
    M[:] = 0.0
    M[0, 0] = th[0] + th[1] * cb * cb
    M[0, 1] = th[2] * cb
    M[1, 0] = M[0, 1]
    M[1, 1] = th[3] + th[4] * sg * sg
    M[2, 2] = th[5]
    # dM/dβ and dM/dγ (M does not depend on α); C = (Ṁ + T − Tᵀ)/2 with T[:, j] = (∂M/∂q_j) q̇
    d11b = -2.0 * th[1] * cb * sb
    d12b = -th[2] * sb
    d22g = 2.0 * th[4] * sg * cg
    b, g = qd[1], qd[2]
    # Ṁ = dM/dβ β̇ + dM/dγ γ̇
    md00, md01, md11 = d11b * b, d12b * b, d22g * g
    # T[:, 1] = dM/dβ q̇, T[:, 2] = dM/dγ q̇, T[:, 0] = 0
    t01 = d11b * qd[0] + d12b * qd[1]
    t12 = d22g * qd[1]
    C[:] = 0.0
    C[0, 0] = 0.5 * md00
    C[0, 1] = 0.5 * (md01 + t01)
    C[1, 0] = 0.5 * (md01 - t01)
    C[1, 1] = 0.5 * md11
    C[1, 2] = 0.5 * t12
    C[2, 1] = -0.5 * t12
    G[0] = -th[6] * sa - th[7] * sa * cb
    G[1] = -th[7] * ca * sb
    G[2] = 0.0


class RigidArm:
    """The analytic model as a :class:`DynamicsModel`; also gives Ṁ, the Eq 21 regressor and
    forward dynamics. ``params`` are :class:`RigidArmParams` (defaults documented there)."""

    def __init__(self, params: RigidArmParams | None = None) -> None:
        self.params = RigidArmParams() if params is None else params
        self.theta = self.params.theta()
        self._M = np.zeros((3, 3))
        self._C = np.zeros((3, 3))
        self._G = np.zeros(3)
        self._zero = np.zeros(3)

    @classmethod
    def from_theta(cls, theta: np.ndarray) -> "RigidArm":
        """Model with parameter vector Θ (8,) in :data:`THETA_NAMES` order."""
        return cls(RigidArmParams(**dict(zip(THETA_NAMES, (float(x) for x in theta)))))

    def scaled(self, factors: np.ndarray) -> "RigidArm":
        """A model with Θ multiplied entrywise by ``factors`` (8,) (e.g. a nominal with ±20 % error)."""
        return self.from_theta(self.theta * np.asarray(factors, dtype=np.float64))

    def mass(self, q: np.ndarray) -> np.ndarray:
        """M(q), (3, 3) kg*m^2."""
        rigid_terms(self.theta, np.asarray(q, dtype=np.float64), self._zero, self._M, self._C, self._G)
        return self._M.copy()

    def coriolis(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """C(q, q̇), (3, 3) N*m*s (Christoffel form)."""
        rigid_terms(self.theta, np.asarray(q, dtype=np.float64), np.asarray(qd, dtype=np.float64), self._M, self._C,
                    self._G)
        return self._C.copy()

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """G(q), (3,) N*m."""
        rigid_terms(self.theta, np.asarray(q, dtype=np.float64), self._zero, self._M, self._C, self._G)
        return self._G.copy()

    def terms(self, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(M, C, G) in one evaluation."""
        M, C, G = np.zeros((3, 3)), np.zeros((3, 3)), np.zeros(3)
        rigid_terms(self.theta, np.asarray(q, dtype=np.float64), np.asarray(qd, dtype=np.float64), M, C, G)
        return M, C, G

    def mass_dot(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """Ṁ = Σ_i (∂M/∂q_i) q̇_i, (3, 3) kg*m^2/s (= C + Cᵀ for the Christoffel C)."""
        _, C, _ = self.terms(q, qd)
        return C + C.T

    def regressor(self, q: np.ndarray, qd: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray:
        """Y (3, 8) with M(q) a + C(q, q̇) v + G(q) = Y Θ (Eq 21; exact, the model is linear in Θ)."""
        Y = np.empty((3, 8))
        M, C, G = np.zeros((3, 3)), np.zeros((3, 3)), np.zeros(3)
        q, qd = np.asarray(q, dtype=np.float64), np.asarray(qd, dtype=np.float64)
        for j in range(8):
            e = np.zeros(8)
            e[j] = 1.0
            rigid_terms(e, q, qd, M, C, G)
            Y[:, j] = M @ a + C @ v + G
        return Y

    def forward(self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """q̈ = M⁻¹(τ − C q̇ − G), rad/s^2."""
        M, C, G = self.terms(q, qd)
        return np.linalg.solve(M, tau - C @ qd - G)


def sine_reference(center: np.ndarray, amplitude: np.ndarray, freq_hz: np.ndarray) -> Callable[[float], Reference]:
    """q_d(t) = center + amplitude sin(2π f t) per joint (rad, rad, Hz), with exact derivatives."""
    c, a, w = (np.asarray(x, dtype=np.float64) * np.ones(3) for x in (center, amplitude, freq_hz))
    w = 2.0 * np.pi * w

    def ref(t: float) -> Reference:
        s, co = np.sin(w * t), np.cos(w * t)
        return Reference(c + a * s, a * w * co, -a * w * w * s)

    return ref


def simulate(plant: RigidArm, controller: Controller, ref: Callable[[float], Reference], t_end: float,
             q0: np.ndarray | None = None, qd0: np.ndarray | None = None, dt: float = 1e-3, substeps: int = 4,
             disturbance: Callable[[float], np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """Closed loop at control period ``dt`` (s): the torque is held over the period (ZOH) while the
    plant is integrated by RK4 in ``substeps`` sub-steps. ``disturbance(t)`` (N*m) adds to the
    motor torque. Returns arrays ``t`` (n,), ``q``, ``qd``, ``q_d``, ``qd_d``, ``tau`` (n, 3)."""
    n = int(round(t_end / dt)) + 1
    r0 = ref(0.0)
    q = np.array(r0.q if q0 is None else q0, dtype=np.float64)
    qd = np.array(r0.qd if qd0 is None else qd0, dtype=np.float64)
    out = {k: np.zeros((n, 3)) for k in ("q", "qd", "q_d", "qd_d", "tau")}
    t = np.arange(n) * dt
    controller.reset()
    h = dt / substeps

    def f(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.concatenate([x[3:], plant.forward(x[:3], x[3:], u)])

    x = np.concatenate([q, qd])
    for i in range(n):
        r = ref(t[i])
        u = np.asarray(controller.update(JointState(x[:3].copy(), x[3:].copy()), r, dt), dtype=np.float64)
        out["q"][i], out["qd"][i], out["q_d"][i], out["qd_d"][i], out["tau"][i] = x[:3], x[3:], r.q, r.qd, u
        if disturbance is not None:
            u = u + disturbance(t[i])
        for _ in range(substeps):
            k1 = f(x, u)
            k2 = f(x + 0.5 * h * k1, u)
            k3 = f(x + 0.5 * h * k2, u)
            k4 = f(x + h * k3, u)
            x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    out["t"] = t
    return out
