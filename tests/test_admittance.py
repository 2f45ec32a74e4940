import numpy as np
import pytest

from ewrehab.control.admittance import (AdmittanceFilter, AdmittanceParams, AdmittanceRule, VariableDampingAdmittance,
                                        VariableDampingParams, deadband, handle_deadband_nm)
from ewrehab.control.types import Reference
from ewrehab.errors import UserInputError

DT = 1e-3
WIDE = dict(q_min=-50.0 / 8, q_max=50.0 / 8, v_max=100.0, a_max=1e4)  # limits that never act


def analytic_step(m, b, k, u, t):
    """x, x', x'' of m x'' + b x' + k x = u (step at t = 0, from rest)."""
    if k == 0.0:  # mass-damper: x' = (u/b)(1 - exp(-b t/m))
        tc = m / b
        ex = np.exp(-t / tc)
        return u / b * (t - tc * (1 - ex)), u / b * (1 - ex), u / m * ex
    wn = np.sqrt(k / m)
    z = b / (2 * np.sqrt(k * m))
    if z < 1:
        wd = wn * np.sqrt(1 - z * z)
        ex = np.exp(-z * wn * t)
        x = u / k * (1 - ex * (np.cos(wd * t) + z / np.sqrt(1 - z * z) * np.sin(wd * t)))
        v = u / k * ex * (wn / np.sqrt(1 - z * z)) * np.sin(wd * t)
    else:
        r1, r2 = -wn * (z - np.sqrt(z * z - 1)), -wn * (z + np.sqrt(z * z - 1))
        x = u / k * (1 + (r2 * np.exp(r1 * t) - r1 * np.exp(r2 * t)) / (r1 - r2))
        v = u / k * r1 * r2 * (np.exp(r1 * t) - np.exp(r2 * t)) / (r1 - r2)
    return x, v, (u - b * v - k * x) / m


@pytest.mark.parametrize("m,b,k,label", [
    (1.0, 4.0, 100.0, "underdamped zeta=0.2"),
    (0.2, 8.0, 20.0, "overdamped zeta=2"),
    (0.05, 0.8, 0.0, "mass-damper, no spring"),
])
def test_step_response_equals_analytic_solution(m, b, k, label):
    n = 3000
    theta0 = np.array([0.1, -0.2, 0.3])
    f = AdmittanceFilter(AdmittanceParams(m_a=m, b_a=b, k_a=k, **WIDE), theta0=theta0)
    u = np.array([0.5, -0.25, 0.125])
    q, qd, qdd = f.process_block(np.tile(u, (n, 1)), DT)
    t = (np.arange(n) + 1) * DT
    for j in range(3):
        x, v, a = analytic_step(m, b, k, u[j], t)
        np.testing.assert_allclose(q[:, j] - theta0[j], x, atol=1e-10 * np.abs(x).max(), rtol=0)
        np.testing.assert_allclose(qd[:, j], v, atol=1e-10 * np.abs(v).max(), rtol=0)
        np.testing.assert_allclose(qdd[:, j], a, atol=1e-10 * np.abs(a).max(), rtol=0)
    if k > 0:  # settles on u/k
        np.testing.assert_allclose(q[-1] - theta0, u / k, rtol=2e-3)


def test_rule_is_the_filter_without_memory():
    p = AdmittanceParams(m_a=(0.5, 0.1, 0.02), b_a=(3.0, 1.0, 0.05), k_a=(10.0, 0.0, 2.0), deadband_nm=(0.2, 0.1, 0.0))
    rule = AdmittanceRule(p)
    f = AdmittanceFilter(p, theta0=np.array([-1.0, 0.0, 0.2]))
    rng = np.random.default_rng(0)
    ref = Reference(np.array([-1.0, 0.0, 0.2]), np.zeros(3), np.zeros(3))
    for _ in range(500):
        tau = rng.normal(0, 1.0, 3)
        ref = rule.update(ref, tau, f.theta_0, DT)
        out = f.update(tau, DT)
        np.testing.assert_array_equal(ref.q, out.q)
        np.testing.assert_array_equal(ref.qd, out.qd)
        np.testing.assert_array_equal(ref.qdd, out.qdd)


def test_process_block_equals_updates_for_random_blocks():
    p = AdmittanceParams(variable_damping=VariableDampingParams())
    tau = np.random.default_rng(3).normal(0, 3.0, (2000, 3))
    a = AdmittanceFilter(p, theta0=np.array([-0.5, 0.0, 0.0]))
    ref = np.array([a.update(x, DT).q for x in tau])
    b = AdmittanceFilter(p, theta0=np.array([-0.5, 0.0, 0.0]))
    rng = np.random.default_rng(4)
    out, i = [], 0
    while i < len(tau):
        k = int(rng.integers(1, 300))
        out.append(b.process_block(tau[i:i + k], DT)[0])
        i += k
    np.testing.assert_array_equal(np.vstack(out), ref)


def test_deadband_is_zero_inside_and_continuous_outside():
    assert deadband(0.3, 0.5) == 0.0 and deadband(-0.5, 0.5) == 0.0
    assert deadband(0.6, 0.5) == pytest.approx(0.1) and deadband(-0.7, 0.5) == pytest.approx(-0.2)
    assert handle_deadband_nm() == pytest.approx((0.5, 0.15, 0.016))
    db = np.array([0.5, 0.15, 0.016])
    p = AdmittanceParams(deadband_nm=db, **WIDE)
    f = AdmittanceFilter(p)
    q, qd, _ = f.process_block(np.tile(0.999 * db, (1000, 1)), DT)
    assert np.all(q == 0.0) and np.all(qd == 0.0)  # inside: no motion at all
    # outside: same as the filter without deadband driven by tau - deadband
    tau = db + np.array([0.3, 0.1, 0.01])
    g = AdmittanceFilter(AdmittanceParams(**WIDE))
    np.testing.assert_allclose(f.process_block(np.tile(tau, (500, 1)), DT)[0],
                               g.process_block(np.tile(tau - db, (500, 1)), DT)[0], rtol=0, atol=1e-15)


def test_limits_are_never_exceeded_and_do_not_wind_up():
    p = AdmittanceParams(m_a=(0.05, 0.01, 0.002), b_a=(0.2, 0.05, 0.01), q_min=(-1.0, -0.5, -0.8),
                         q_max=(0.2, 0.5, 0.8), v_max=(1.5, 2.0, 2.5), a_max=(10.0, 30.0, 40.0))
    rng = np.random.default_rng(7)
    n = 20000
    tau = np.repeat(rng.normal(0, 1.0, (n // 200, 3)) * [5.0, 1.0, 0.5], 200, axis=0) + rng.normal(0, 0.2, (n, 3))
    tau[5000:6000], tau[6000:7000] = 3.0, -3.0  # make sure both ends are visited
    f = AdmittanceFilter(p, theta0=np.array([-0.5, 0.0, 0.0]))
    q, qd, qdd = f.process_block(tau, DT)
    lo, hi = np.array(p.q_min), np.array(p.q_max)
    vmax, amax = np.array(p.v_max), np.array(p.a_max)
    assert np.all(q >= lo) and np.all(q <= hi)
    assert np.all(np.abs(qd) <= vmax * (1 + 1e-12))
    assert np.all(np.abs(qdd) <= amax * (1 + 1e-12))
    dv = np.diff(np.vstack([np.zeros(3), qd]), axis=0) / DT
    assert np.all(np.abs(dv) <= amax * (1 + 1e-9))
    # every limit was actually reached
    assert np.all(np.isclose(q, hi).any(axis=0)) and np.all(np.isclose(q, lo).any(axis=0))
    assert np.all((np.abs(qd) >= vmax * (1 - 1e-12)).any(axis=0))
    assert np.all((np.abs(qdd) >= amax * (1 - 1e-12)).any(axis=0))

    # push into the upper limit for 2 s, then pull: it leaves on the first sample (no windup)
    g = AdmittanceFilter(p, theta0=np.array([0.0, 0.0, 0.0]))
    q, qd, _ = g.process_block(np.tile([2.0, 0.5, 0.2], (2000, 1)), DT)
    np.testing.assert_array_equal(q[-1], hi)
    assert np.all(qd[-1] == 0.0)
    q2, qd2, _ = g.process_block(np.tile([-2.0, -0.5, -0.2], (3, 1)), DT)
    assert np.all(q2[0] < hi) and np.all(qd2[0] < 0)
    np.testing.assert_allclose(qd2[0], -amax * DT)  # accelerates away at a_max from the first sample


def test_bump_free_parameter_change():
    p1 = AdmittanceParams(m_a=(0.2, 0.05, 0.005), b_a=(2.0, 0.8, 0.08), k_a=(5.0, 0.0, 0.1), **WIDE)
    p2 = AdmittanceParams(m_a=(0.8, 0.01, 0.02), b_a=(0.5, 3.0, 0.01), k_a=(0.0, 10.0, 0.0), **WIDE)
    tau = np.tile([1.5, 0.5, 0.05], (1000, 1))
    f = AdmittanceFilter(p1)
    q1, qd1, _ = f.process_block(tau[:500], DT)
    before = f.state
    f.set_params(p2)
    after = f.state
    np.testing.assert_array_equal(before.q, after.q)
    np.testing.assert_array_equal(before.qd, after.qd)
    q2, qd2, _ = f.process_block(tau[500:], DT)
    # the first step after the switch is an ordinary step of the new model: the velocity changes
    # by its acceleration times dt, the angle by qd dt plus half of that
    m2, b2, k2 = (np.array(getattr(p2, n)) for n in ("m_a", "b_a", "k_a"))
    a_new = np.abs(tau[0] - b2 * qd1[-1] - k2 * q1[-1]) / m2
    assert np.all(np.abs(qd2[0] - qd1[-1]) <= 1.01 * a_new * DT)
    assert np.all(np.abs(q2[0] - q1[-1] - qd1[-1] * DT) <= 0.51 * a_new * DT**2)
    # a new limit below the current angle projects the state onto it (one-off, requested)
    f.set_params(p2.model_copy(update={"q_max": (0.01, 6.0, 6.0)}))
    assert f.state.q[0] == 0.01 and f.state.qd[0] == 0.0


def smoothstep(t, t0, T):
    x = np.clip((t - t0) / T, 0.0, 1.0)
    return x * x * (3 - 2 * x)


@pytest.mark.parametrize("ramp_s", [0.005, 0.02, 0.1, 0.4])
def test_variable_damping_lowers_peak_jerk_of_a_step_like_torque(ramp_s):
    n = 2500
    t = np.arange(n) * DT
    tau = np.outer(smoothstep(t, 0.1, ramp_s), [3.0, 1.0, 0.1])
    base = AdmittanceParams(**WIDE)
    const = AdmittanceFilter(base)
    var = VariableDampingAdmittance(base)
    qc, qdc, ac = const.process_block(tau, DT)
    damping = []
    qv, qdv, av = [], [], []
    for x in tau:
        r = var.update(x, DT)
        qv.append(r.q), qdv.append(r.qd), av.append(r.qdd), damping.append(var.damping)
    av, damping = np.array(av), np.array(damping)
    jerk_c = np.abs(np.diff(ac, axis=0)).max(axis=0) / DT
    jerk_v = np.abs(np.diff(av, axis=0)).max(axis=0) / DT
    # measured ratios (docs/control.md): 0.90-0.94 at 5 ms, 0.77-0.83 at 20 ms, 0.46-0.59 at 0.1-0.4 s
    assert np.all(jerk_v < 0.97 * jerk_c)
    assert np.all(np.abs(av).max(axis=0) < np.abs(ac).max(axis=0))  # peak acceleration too
    b0 = np.array(base.b_a)
    bx = np.array(VariableDampingParams().b_extra)
    assert np.all(damping.max(axis=0) > b0 + 0.3 * bx)  # damping rose during the change
    np.testing.assert_allclose(damping[-1], b0, atol=2e-3 * bx.max())  # and relaxed back


def test_invalid_parameters_and_inputs_raise_user_input_error():
    for bad in (dict(m_a=0.0), dict(b_a=-1.0), dict(k_a=-0.1), dict(m_a=(1.0, 2.0)), dict(q_min=1.0, q_max=0.5),
                dict(v_max=0.0), dict(m_a=1e3), dict(foo=1)):
        with pytest.raises(UserInputError):
            AdmittanceParams(**bad)
    with pytest.raises(UserInputError):
        VariableDampingParams(rate_ref_nm_s=0.0)
    f = AdmittanceFilter()
    with pytest.raises(UserInputError):
        f.reset(np.array([1.0, 0.0, 0.0]))  # elbow start above q_max = 0.17 rad
    with pytest.raises(UserInputError):
        f.update(np.zeros(3), 0.0)
    with pytest.raises(UserInputError):
        f.update(np.zeros(2), DT)
    with pytest.raises(UserInputError):
        f.process_block(np.zeros((5, 2)), DT)


def test_update_returns_fresh_arrays_and_checks_every_new_period():
    f = AdmittanceFilter(AdmittanceParams(), theta0=np.array([-1.0, 0.0, 0.0]))
    g = AdmittanceFilter(AdmittanceParams(), theta0=np.array([-1.0, 0.0, 0.0]))
    refs = [f.update(np.array([0.5, 0.1, 0.0]), DT) for _ in range(3)]
    assert refs[0].q[0] < refs[1].q[0] < refs[2].q[0]  # earlier references are not overwritten
    for r in refs:
        np.testing.assert_array_equal(r.q, g.update([0.5, 0.1, 0], np.float64(DT)).q)  # list, numpy scalar dt
    with pytest.raises(UserInputError):
        f.update(np.zeros(3), 0.2)  # a new period is checked though DT passed before
    with pytest.raises(UserInputError):
        f.update(np.zeros(3), float("nan"))
