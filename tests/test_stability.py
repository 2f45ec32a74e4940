"""Lyapunov check of DE-SMC (Eqs 26-30) on the rigid model: V = ½ sᵀ M(q) s along closed-loop
trajectories, continuous-time control law, fine fixed-step RK4."""

import numpy as np
import pytest

from ewrehab.control.controllers import DESMC, DESMCParams
from ewrehab.control.rigid import RigidArm, sine_reference
from ewrehab.control.types import JointState

TRUTH = RigidArm()
FACTORS = np.array([1.2, 0.8, 1.2, 0.8, 1.2, 0.8, 1.2, 0.8])  # every parameter 20 % off
P_HAT = 0.2 * np.abs(TRUTH.theta)  # the bounds |φ_j| <= p̂_j of Eq 21
SINE = sine_reference([-1.0, 0.0, 0.0], [0.4, 0.3, 0.5], [0.5, 0.5, 0.5])
H = 1e-4  # RK4 step, s
T_END = 2.0
OFFSET = np.array([0.1, -0.1, 0.1])  # initial error, rad: s(0) = Λ e(0) = (4, -4, 4) rad/s
#: K2 >= max_t ŷ p̂ along this trajectory (measured 3.2, 0.25, 0.086 N*m): the Eq 30 condition
PROOF_GAINS = dict(k2=(5.0, 0.5, 0.25))


def closed_loop(ctrl, t_end=T_END, h=H):
    """Truth + controller evaluated at every RK4 stage (no sampling); returns t (n,), x (n, 6)."""
    n = int(round(t_end / h))
    x = np.concatenate([SINE(0.0).q + OFFSET, SINE(0.0).qd])
    X = np.empty((n + 1, 6))
    X[0] = x

    def f(t, x):
        u = ctrl.update(JointState(x[:3], x[3:]), SINE(t), h)
        return np.concatenate([x[3:], TRUTH.forward(x[:3], x[3:], u)])

    for i in range(n):
        t = i * h
        k1 = f(t, x)
        k2 = f(t + h / 2, x + h / 2 * k1)
        k3 = f(t + h / 2, x + h / 2 * k2)
        k4 = f(t + h, x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        X[i + 1] = x
    return np.arange(n + 1) * h, X


def lyapunov(ctrl, nominal, t, X):
    """V, V̇ = sᵀMṡ + ½sᵀṀs (Eq 27), the printed Eq 29 sᵀ(YΘ̃ − τ_c), the term sᵀM(Λ − Ω)ė it
    drops when Ω ≠ Λ, the Eq 30 bound Σ|s_i| ŷ_i p̂ − sᵀτ_c and the per-joint ŷp̂ (d)."""
    p = ctrl.params
    lam = np.array(p.lam)
    omega = lam if p.omega is None else np.array(p.omega)
    theta_err = TRUTH.theta - nominal.theta
    out = {k: np.empty(len(t)) for k in ("V", "Vdot", "eq29", "omega_term", "bound")}
    out["s"], out["d"], out["tau_c"] = np.empty((len(t), 3)), np.empty((len(t), 3)), np.empty((len(t), 3))
    for i, ti in enumerate(t):
        q, qd = X[i, :3], X[i, 3:]
        r = SINE(ti)
        u = ctrl.update(JointState(q, qd), r, H)
        s, tc = ctrl.last_s, ctrl.last_tau_c
        e, ed = r.q - q, r.qd - qd
        M = TRUTH.mass(q)
        sdot = r.qdd + lam * ed - TRUTH.forward(q, qd, u)  # d/dt θ̇_r − q̈
        out["V"][i] = 0.5 * s @ M @ s
        out["Vdot"][i] = s @ M @ sdot + 0.5 * s @ TRUTH.mass_dot(q, qd) @ s
        Y = TRUTH.regressor(q, qd, r.qd + lam * e, r.qdd + omega * ed)
        out["eq29"][i] = s @ (Y @ theta_err - tc)  # as printed
        out["omega_term"][i] = s @ M @ ((lam - omega) * ed)  # 0 when Ω = Λ
        d = np.abs(Y) @ P_HAT
        out["bound"][i] = np.sum(np.abs(s) * d - s * tc)
        out["s"][i], out["d"][i], out["tau_c"][i] = s, d, tc
    return out


def ball_radius(ctrl, d):
    """r with K1 r^α + K2 r^β + K3 r = d per joint (outside it every joint's term of V̇ is < 0)."""
    p = ctrl.params
    k1, k2, k3 = (np.array(x) for x in (p.k1, p.k2, p.k3))
    lo, hi = np.zeros_like(d), np.full_like(d, 100.0)
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        big = k1 * mid**p.alpha + k2 * mid**p.beta + k3 * mid > d
        hi, lo = np.where(big, mid, hi), np.where(big, lo, mid)
    return hi


@pytest.fixture(scope="module")
def within_bounds():
    nominal = TRUTH.scaled(FACTORS)
    ctrl = DESMC(DESMCParams(**PROOF_GAINS), model=nominal)
    t, X = closed_loop(ctrl)
    return ctrl, t, lyapunov(ctrl, nominal, t, X)


def test_rigid_model_is_a_valid_lagrangian_model():
    rng = np.random.default_rng(0)
    eps = 1e-6
    for _ in range(20):
        q, qd, v, a = rng.uniform(-1.5, 1.5, (4, 3))
        M, C, G = TRUTH.terms(q, qd)
        assert np.all(np.linalg.eigvalsh(M) > 0)
        dM = [(TRUTH.mass(q + eps * np.eye(3)[i]) - TRUTH.mass(q - eps * np.eye(3)[i])) / (2 * eps) for i in range(3)]
        # Christoffel symbols of the first kind, by finite differences of M
        C_fd = np.array([[sum(0.5 * (dM[i][k, j] + dM[j][k, i] - dM[k][i, j]) * qd[i] for i in range(3))
                          for j in range(3)] for k in range(3)])
        np.testing.assert_allclose(C, C_fd, atol=1e-9)
        Mdot = sum(dM[i] * qd[i] for i in range(3))
        np.testing.assert_allclose(TRUTH.mass_dot(q, qd), Mdot, atol=1e-9)
        N = Mdot - 2 * C
        np.testing.assert_allclose(N, -N.T, atol=1e-9)  # skew-symmetry used by Eq 28
        U = lambda q: TRUTH.params.g_elbow * np.cos(q[0]) + TRUTH.params.g_wrist * np.cos(q[0]) * np.cos(q[1])
        G_fd = [(U(q + eps * np.eye(3)[i]) - U(q - eps * np.eye(3)[i])) / (2 * eps) for i in range(3)]
        np.testing.assert_allclose(G, G_fd, atol=1e-8)
        np.testing.assert_allclose(TRUTH.regressor(q, qd, v, a) @ TRUTH.theta, M @ a + C @ v + G, atol=1e-14)


def test_sign_chain_of_eqs_27_to_29(within_bounds):
    _, t, L = within_bounds
    # Eq 27 (analytic V̇) equals Eq 29 sᵀ(YΘ̃ − τ_c) at every sample: the printed +τ_c in Eq 23 is right
    assert np.all(L["omega_term"] == 0.0)
    np.testing.assert_allclose(L["Vdot"], L["eq29"], rtol=1e-9, atol=1e-12 * np.abs(L["Vdot"]).max())
    # and the analytic V̇ is the derivative of V along the trajectory (central differences)
    fd = (L["V"][2:] - L["V"][:-2]) / (2 * H)
    scale = np.abs(L["Vdot"]).max()
    np.testing.assert_allclose(fd, L["Vdot"][1:-1], rtol=1e-4, atol=1e-8 * scale)
    assert np.all(np.sign(fd[t[1:-1] < 0.05]) == -1) and np.all(L["Vdot"][t < 0.05] < 0)  # reaching: V falls


def test_lyapunov_function_does_not_increase_within_the_bounds(within_bounds):
    ctrl, t, L = within_bounds
    V, Vdot, s, d = L["V"], L["Vdot"], L["s"], L["d"]
    p = ctrl.params
    k2 = np.array(p.k2)
    assert np.all(k2 >= d.max(axis=0))  # the gains satisfy Eq 30's k >= ŷ p̂
    # the middle line of Eq 30 with |φ| <= p̂: V̇ <= Σ |s_i| ŷ_i p̂ − sᵀ τ_c, at every sample
    assert np.all(Vdot <= L["bound"] + 1e-12)
    # V̇ < 0 wherever every joint is outside its ultimate ball (the whole reaching phase: the
    # wrist enters its ball at 19 ms, the elbow at 107 ms)
    r = ball_radius(ctrl, d)
    outside = np.all(np.abs(s) > r, axis=1)
    assert outside[t < 0.015].all() and np.all(Vdot[outside] < 0)
    # inside the ball V̇ may be positive, but by at most β/(1+β) d σ*, σ* = (d/((1+β)K2))^(1/β)
    b = p.beta
    tol = np.sum(b / (1 + b) * d * (d / ((1 + b) * k2)) ** (1 / b), axis=1)
    assert np.all(Vdot <= tol + 1e-12)
    assert Vdot.max() < 1e-7 * np.abs(Vdot).max()  # measured: 7e-6 W against -150 W at t = 0
    # so V never rises above its running minimum by more than that tolerance integrated
    slack = np.cumsum(tol) * H
    assert np.all(V - np.minimum.accumulate(V) <= slack - np.minimum.accumulate(slack) + 1e-12)
    # s -> the ball: V falls by > 1e5 and |s| ends below the largest ball radius seen after 1 s
    assert V[-1] < 1e-5 * V[0]
    late = t >= 1.0
    assert np.all(np.abs(s[late]).max(axis=0) <= 1.001 * r[late].max(axis=0))
    assert np.all(np.abs(s[late]).max(axis=0) < [6e-3, 2e-4, 5e-4])  # rad/s (measured 5.2e-3, 1.1e-4, 3.8e-4)


def test_exact_model_gives_monotone_v_and_s_to_zero():
    ctrl = DESMC(model=TRUTH)  # default gains, Θ̃ = 0
    t, X = closed_loop(ctrl, t_end=1.0)
    L = lyapunov(ctrl, TRUTH, t, X)
    assert np.all(L["Vdot"] <= 1e-15)
    assert np.all(np.diff(L["V"]) <= 1e-15)
    assert np.all(np.abs(L["s"][t >= 0.5]) < 1e-6)


WEAK_GAINS = dict(k1=(5e-4, 2.5e-5, 1.25e-5), k2=(1e-3, 5e-5, 2.5e-5), k3=(8e-3, 4e-4, 2e-4))  # 1/1000 of default


@pytest.mark.parametrize("case", ["gains below y_hat p_hat", "model error beyond p_hat"])
def test_violating_the_bounds_makes_v_increase(case):
    if case == "gains below y_hat p_hat":  # |φ| <= p̂ holds, k >= ŷ p̂ does not
        nominal, params = TRUTH.scaled(FACTORS), DESMCParams(**WEAK_GAINS)
    else:  # the Eq 30 gains, but every parameter 80 % off while p̂ allows 20 %
        nominal, params = TRUTH.scaled(np.full(8, 0.2)), DESMCParams(**PROOF_GAINS)
    ctrl = DESMC(params, model=nominal)
    t, X = closed_loop(ctrl)
    L = lyapunov(ctrl, nominal, t, X)
    np.testing.assert_allclose(L["Vdot"], L["eq29"], rtol=1e-9, atol=1e-12 * np.abs(L["Vdot"]).max())  # algebra holds
    V, Vdot = L["V"], L["Vdot"]
    rise = V - np.minimum.accumulate(V)  # how far V climbs back above its running minimum
    late_s = np.abs(L["s"][t >= 1.0]).max(axis=0)
    if case == "gains below y_hat p_hat":
        assert np.all(Vdot <= L["bound"] + 1e-12)  # the Eq 30 bound is still valid, but positive:
        assert L["bound"].max() > 1.0 and Vdot.max() > 1.0  # W (measured 1.4)
        assert rise.max() > 1.0 and V.max() > V[0]  # J (measured 1.17; V peaks at 2.9 > V(0) = 1.7)
        assert np.all(late_s > 1.0)  # rad/s (measured 4-5): s does not converge
    else:
        assert np.any(Vdot > L["bound"] + 1e-3)  # the bound itself breaks: |φ| <= p̂ was needed
        assert Vdot.max() > 1.0 and rise.max() > 1e-2  # W, J (measured 3.2, 0.044)
        assert late_s[0] > 10 * 5.2e-3  # elbow residual 15x the within-bounds one (measured 0.079)


def test_omega_different_from_lambda_adds_a_term_eq_30_ignores():
    nominal = TRUTH.scaled(FACTORS)
    ctrl = DESMC(DESMCParams(**PROOF_GAINS, omega=(10.0, 10.0, 10.0)), model=nominal)
    t, X = closed_loop(ctrl, t_end=0.2)
    L = lyapunov(ctrl, nominal, t, X)
    # V̇ = sᵀ[YΘ̃ − τ_c + M(Λ − Ω)ė]: the identity holds with the extra term ...
    np.testing.assert_allclose(L["Vdot"], L["eq29"] + L["omega_term"], rtol=1e-9, atol=1e-12 * np.abs(L["Vdot"]).max())
    # ... which is not small (measured -21 to +4 W) and takes either sign
    extra = L["omega_term"]
    assert np.abs(extra).max() > 1.0 and extra.max() > 0 and np.abs(L["Vdot"] - L["eq29"]).max() > 1.0
