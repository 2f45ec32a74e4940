"""Handle force -> joint torques (Eqs 1-13): physical invariants, the paper's printed
equations under their own axis labels, streaming == batch, tare and weight compensation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ewrehab.errors import UserInputError
from ewrehab.sensing.force_torque import (
    N_PARAMS,
    ForceTorqueConverter,
    HandleGeometry,
    elbow_lever_m,
    force_torque_tick,
    forces_to_torques,
    handle_weight_in_sensor,
    joint_torques,
    joint_torques_batch,
    pack_params,
    sensor_force_for_torques,
    sensor_rotation,
    torque_matrix,
)

GEOM = HandleGeometry()
H, N, M = GEOM.h_m, GEOM.n_m, GEOM.m_m


def rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def hom(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = R, p
    return out


def oracle_eqs_6_10(f: np.ndarray, q: np.ndarray, g: HandleGeometry) -> np.ndarray:
    """Eqs 6-10 written out literally with homogeneous transforms and projected cross products."""
    a, b, c = q
    R = rx(a) @ ry(b) @ rz(c)
    OP = np.array([0.0, -g.h_m * math.sin(a), g.h_m * math.cos(a)])  # Eq 1
    Rp = rz(g.theta_rad)  # Eq 4
    th = g.theta_rad
    PPp = np.array([g.n_m * math.cos(th + math.pi / 2), g.n_m * math.sin(th + math.pi / 2), g.m_m])  # Eq 5
    H6 = hom(R, OP) @ hom(Rp, PPp)
    OM = (H6 @ np.append(f, 1.0))[:3]  # Eq 6
    OPp = (H6 @ np.array([0.0, 0.0, 0.0, 1.0]))[:3]  # Eq 7
    PM = OM - OPp  # Eq 8
    i, j = np.eye(3)[0], np.eye(3)[1]
    mx = np.cross(OPp - (OPp @ i) * i, PM - (PM @ i) * i) @ i  # Eq 9
    RP = rx(a) @ ry(b)  # frame {P}
    r_p, F_p = RP.T @ (OPp - OP), RP.T @ PM
    my = np.cross(r_p - (r_p @ j) * j, F_p - (F_p @ j) * j) @ j  # Eq 10
    mz = (R @ Rp)[:, 2] @ np.cross(OPp - OP, PM)  # sensor Z axis through P
    return np.array([mx, my, mz])


def printed_eq11(f, a, b, g, h, m, n):
    """Eq 11 as printed, with its 80 replaced by m and 8 by n (paper's axis labels)."""
    fx, fy, fz = f
    ca, sa, cb, sb, cg, sg = math.cos(a), math.sin(a), math.cos(b), math.sin(b), math.cos(g), math.sin(g)
    return (fx * ca * cb - fy * (sa * cg + ca * sb * sg) + fz * (sa * sg - ca * sb * cg)) * (
        n * ca * sg + h * sa + m * cb * sa + n * sa * sb * cg
    ) + (fz * (ca * sg + sa * sb * cg) - fy * (ca * cg - sa * sb * sg) - fx * sa * cb) * (
        h * ca - n * sa * sg + m * ca * cb + n * ca * sb * cg
    )


def printed_eq12(f, g, m, n):
    fx, fy, fz = f
    return -(n * fx * math.cos(g) + m * fy * math.sin(g) + m * fz * math.cos(g))


def printed_eq13(f, n):
    return -f[1] * n


def random_poses(rng: np.random.Generator, k: int) -> np.ndarray:
    return rng.uniform(-1.6, 1.6, size=(k, 3))


# --- geometry configuration ---------------------------------------------------------------


def test_defaults_are_the_paper_geometry_in_si():
    assert (GEOM.h_m, GEOM.n_m, GEOM.m_m, GEOM.theta_rad) == (0.25, 0.008, 0.075, 0.0)
    assert GEOM.handle_mass_kg == 0.15
    assert GEOM.gravity_o == (0.0, 0.0, -9.81)


@pytest.mark.parametrize(
    "bad",
    [
        {"h_m": 0.0},
        {"n_m": -0.008},
        {"m_m": 75.0},  # millimetres passed as metres
        {"theta_rad": 90.0},  # degrees passed as radians
        {"handle_mass_kg": -0.1},
        {"h_m": float("nan")},
        {"gravity_o": (0.0, 0.0, float("inf"))},
        {"handle_com_m": (0.0, 0.0)},
        {"h_mm": 250.0},
    ],
)
def test_invalid_geometry_raises_one_line_user_input_error(bad):
    with pytest.raises(UserInputError) as info:
        HandleGeometry(**bad)
    assert "\n" not in str(info.value)
    assert str(info.value).startswith("invalid HandleGeometry: ")


def test_geometry_is_frozen_and_accepted_as_mapping():
    with pytest.raises(Exception):
        GEOM.h_m = 0.3  # type: ignore[misc]
    q = [0.1, 0.2, 0.3]
    np.testing.assert_allclose(torque_matrix(q, {"h_m": 0.25}), torque_matrix(q, GEOM))
    with pytest.raises(UserInputError):
        ForceTorqueConverter(geom=0.25)  # type: ignore[arg-type]


# --- the map against Eqs 6-10 and its closed form ----------------------------------------


def test_matches_literal_homogeneous_transform_form_of_eqs_6_to_10():
    rng = np.random.default_rng(1)
    for k in range(40):
        g = HandleGeometry(h_m=rng.uniform(0.15, 0.35), theta_rad=rng.uniform(-3, 3))
        q, f = rng.uniform(-1.6, 1.6, 3), rng.normal(0, 20, 3)
        np.testing.assert_allclose(joint_torques(f, q, g), oracle_eqs_6_10(f, q, g), atol=1e-12)


def test_closed_form_of_torque_matrix():
    # phi = gamma + theta; rows as in docs/force_torque.md.
    rng = np.random.default_rng(2)
    for k in range(20):
        g = HandleGeometry(h_m=rng.uniform(0.15, 0.35), theta_rad=rng.uniform(-3, 3))
        a, b, c = rng.uniform(-1.6, 1.6, 3)
        phi = c + g.theta_rad
        cp, sp, cb, sb = math.cos(phi), math.sin(phi), math.cos(b), math.sin(b)
        lev = g.h_m + g.m_m * cb
        expected = np.array(
            [
                [-lev * sp - g.n_m * sb, -lev * cp, g.n_m * cb * cp],
                [g.m_m * cp, -g.m_m * sp, g.n_m * sp],
                [-g.n_m, 0.0, 0.0],
            ]
        )
        np.testing.assert_allclose(torque_matrix([a, b, c], g), expected, atol=1e-15)
        assert np.linalg.det(expected) == pytest.approx(g.n_m**2 * g.h_m * sp * cp, abs=1e-15)


def test_reference_pose_numbers():
    # q = 0, theta = 0: P' = (0, n, h + m) in {O}; tau_e = n fz - (h+m) fy, tau_w = m fx, tau_r = -n fx.
    tau = joint_torques([2.0, 3.0, 5.0], [0.0, 0.0, 0.0], GEOM)
    np.testing.assert_allclose(tau, [0.008 * 5 - 0.325 * 3, 0.075 * 2, -0.008 * 2], atol=1e-15)
    assert elbow_lever_m([0.0, 0.0, 0.0], GEOM) == pytest.approx(math.hypot(0.008, 0.325), abs=1e-15)


# --- physical invariants -----------------------------------------------------------------


def test_force_through_an_axis_gives_zero_torque_about_it():
    rng = np.random.default_rng(3)
    for q in random_poses(rng, 30):
        RS = sensor_rotation(q, GEOM)
        a, b = q[0], q[1]
        OP = np.array([0.0, -H * math.sin(a), H * math.cos(a)])
        OPp = OP + RS @ np.array([0.0, N, M])
        wrist_axis = (rx(a) @ ry(b))[:, 1]
        # Elbow: along O->P' (meets the axis) and parallel to X of {O}.
        assert joint_torques(RS.T @ (7.0 * OPp), q, GEOM)[0] == pytest.approx(0.0, abs=1e-13)
        assert joint_torques(RS.T @ np.array([9.0, 0, 0]), q, GEOM)[0] == pytest.approx(0.0, abs=1e-13)
        # Wrist: parallel to Y of {P}; along P->P' meets both wrist and radioulnar axes.
        assert joint_torques(RS.T @ (4.0 * wrist_axis), q, GEOM)[1] == pytest.approx(0.0, abs=1e-13)
        np.testing.assert_allclose(joint_torques(RS.T @ (30.0 * (OPp - OP)), q, GEOM)[1:], 0.0, atol=1e-13)
        # Radioulnar: along the forearm (sensor Z).
        assert joint_torques([0.0, 0.0, 12.0], q, GEOM)[2] == pytest.approx(0.0, abs=1e-15)


def test_perpendicular_force_gives_force_times_lever():
    rng = np.random.default_rng(4)
    for q in random_poses(rng, 30):
        RS = sensor_rotation(q, GEOM)
        a = q[0]
        OPp = np.array([0.0, -H * math.sin(a), H * math.cos(a)]) + RS @ np.array([0.0, N, M])
        r_perp = OPp * np.array([0.0, 1.0, 1.0])
        t = np.cross([1.0, 0.0, 0.0], r_perp / np.linalg.norm(r_perp))
        lever = elbow_lever_m(q, GEOM)
        assert lever == pytest.approx(np.linalg.norm(r_perp), abs=1e-15)
        assert joint_torques(RS.T @ (15.0 * t), q, GEOM)[0] == pytest.approx(15.0 * lever, abs=1e-12)
    # Wrist: at gamma + theta = 0 a force along X of {P} acts at distance m from the Y axis.
    tau_w = joint_torques([10.0, 0.0, 0.0], [0.4, -0.3, 0.0], GEOM)[1]
    assert tau_w == pytest.approx(10.0 * 0.075, abs=1e-14)
    # Elbow lever at beta = gamma = theta = 0 is independent of alpha.
    for a in (-1.4, -0.8, 0.0, 0.7):
        assert elbow_lever_m([a, 0.0, 0.0], GEOM) == pytest.approx(math.hypot(N, H + M), abs=1e-15)


def test_consistent_under_rotation():
    rng = np.random.default_rng(5)
    for q in random_poses(rng, 20):
        T = torque_matrix(q, GEOM)
        # The sensor rides on the forearm: turning the whole arm about the elbow axis
        # changes neither r nor F relative to that axis.
        for a in rng.uniform(-3, 3, 3):
            np.testing.assert_allclose(torque_matrix([a, q[1], q[2]], GEOM), T, atol=1e-14)
        # Mount angle and radioulnar angle are turns about the same axis: a sensor mounted
        # at theta with the handle at gamma - theta is the same physical pose (same frame,
        # same P'), so the same reading gives the same torques.
        th = rng.uniform(-1, 1)
        g_th = HandleGeometry(theta_rad=th)
        q_th = [q[0], q[1], q[2] - th]
        np.testing.assert_allclose(sensor_rotation(q_th, g_th), sensor_rotation(q, GEOM), atol=1e-15)
        np.testing.assert_allclose(torque_matrix(q_th, g_th), T, atol=1e-14)


def test_wrist_and_radioulnar_do_not_depend_on_alpha_beta_h():
    rng = np.random.default_rng(6)
    ref = torque_matrix([0.0, 0.0, 0.37], GEOM)
    for a, b in rng.uniform(-1.6, 1.6, (10, 2)):
        g = HandleGeometry(h_m=rng.uniform(0.15, 0.35))
        np.testing.assert_allclose(torque_matrix([a, b, 0.37], g)[1:], ref[1:], atol=1e-15)


def test_eq13_corrected_radioulnar_is_minus_n_fx_at_every_pose():
    rng = np.random.default_rng(7)
    for q in random_poses(rng, 20):
        g = HandleGeometry(theta_rad=rng.uniform(-3, 3))
        f = rng.normal(0, 10, 3)
        assert joint_torques(f, q, g)[2] == pytest.approx(-0.008 * f[0], abs=1e-14)


# --- the printed Eqs 11-13 -----------------------------------------------------------------


def paper_to_ours(f_paper: np.ndarray) -> np.ndarray:
    """Paper's sensor labels -> ours (x_p = z, y_p = -x, z_p = -y), with theta = 90 deg."""
    return np.array([-f_paper[1], -f_paper[2], f_paper[0]])


def test_printed_eqs_11_to_13_are_our_map_in_the_papers_labels():
    # With 80 -> m and 8 -> n, Eqs 11-13 are exactly -T(q; theta=pi/2) applied to the relabelled force.
    g90 = HandleGeometry(theta_rad=math.pi / 2)
    rng = np.random.default_rng(8)
    for q in random_poses(rng, 40):
        h = rng.uniform(0.15, 0.35)
        g = HandleGeometry(h_m=h, theta_rad=math.pi / 2)
        fp = rng.normal(0, 20, 3)
        tau = -joint_torques(paper_to_ours(fp), q, g)
        assert tau[0] == pytest.approx(printed_eq11(fp, *q, h, M, N), abs=1e-12)
        assert tau[1] == pytest.approx(printed_eq12(fp, q[2], M, N), abs=1e-12)
        assert tau[2] == pytest.approx(printed_eq13(fp, N), abs=1e-14)
    assert g90.theta_rad == pytest.approx(math.pi / 2)


def test_printed_eq11_coefficient_80_corresponds_to_m_80mm_not_75():
    # Printed numbers in mm (h = 250 mm) give N*mm; they equal our map only with m = 80 mm.
    q, fp = np.array([-0.9, 0.3, 0.5]), np.array([3.0, -4.0, 6.0])
    printed_nmm = printed_eq11(fp, *q, 250.0, 80.0, 8.0)
    ours_80 = -joint_torques(paper_to_ours(fp), q, HandleGeometry(m_m=0.080, theta_rad=math.pi / 2))[0]
    ours_75 = -joint_torques(paper_to_ours(fp), q, HandleGeometry(theta_rad=math.pi / 2))[0]
    assert printed_nmm / 1000.0 == pytest.approx(ours_80, abs=1e-12)
    # The 5 mm error enters through the term -m cos(beta) F_y of {P}.
    f_py = (rz(q[2] + math.pi / 2) @ paper_to_ours(fp))[1]
    assert ours_80 - ours_75 == pytest.approx(0.005 * math.cos(q[1]) * f_py, abs=1e-12)


def test_printed_eq11_corrected_does_not_depend_on_alpha():
    fp, b, g = np.array([1.0, 2.0, -3.0]), 0.4, -0.6
    vals = [printed_eq11(fp, a, b, g, H, M, N) for a in (-1.4, -0.7, 0.0, 0.9)]
    np.testing.assert_allclose(vals, vals[0], atol=1e-14)


def test_literal_eq13_label_does_not_hold_in_the_eq4_eq5_sensor_frame():
    # In the frame Eqs 4-5 define, a pure f_y produces no radioulnar torque.
    assert joint_torques([0.0, 10.0, 0.0], [0.2, 0.1, 0.3], GEOM)[2] == pytest.approx(0.0, abs=1e-15)
    assert printed_eq13([0.0, 10.0, 0.0], N) == pytest.approx(-0.08)


# --- matrix forms ---------------------------------------------------------------------------


def test_batch_equals_rows_and_broadcasts_a_single_pose():
    rng = np.random.default_rng(9)
    F, Q = rng.normal(0, 10, (50, 3)), random_poses(rng, 50)
    rows = np.array([torque_matrix(q, GEOM) @ f for f, q in zip(F, Q)])
    np.testing.assert_allclose(joint_torques_batch(F, Q, GEOM), rows, atol=1e-14)
    np.testing.assert_allclose(
        joint_torques_batch(F, Q[0], GEOM), F @ torque_matrix(Q[0], GEOM).T, atol=1e-14
    )


def test_sensor_force_for_torques_round_trips():
    rng = np.random.default_rng(10)
    for q in random_poses(rng, 30):
        if abs(math.sin(2 * q[2])) < 0.05:
            continue
        tau = rng.normal(0, 2, 3)
        f = sensor_force_for_torques(tau, q, GEOM)
        np.testing.assert_allclose(torque_matrix(q, GEOM) @ f, tau, atol=1e-10)
        f0 = rng.normal(0, 10, 3)
        f_back = sensor_force_for_torques(joint_torques(f0, q, GEOM), q, GEOM)
        np.testing.assert_allclose(f_back, f0, atol=1e-9)


def test_sensor_force_for_torques_at_singular_pose_is_min_norm_least_squares():
    q = np.array([-0.5, 0.0, 0.0])  # gamma + theta = 0: wrist and radioulnar both set by f_x alone
    T = torque_matrix(q, GEOM)
    assert np.linalg.matrix_rank(T) == 2
    f0 = np.array([4.0, -2.0, 7.0])
    tau = T @ f0
    f = sensor_force_for_torques(tau, q, GEOM)
    np.testing.assert_allclose(T @ f, tau, atol=1e-12)
    assert np.linalg.norm(f) < np.linalg.norm(f0)
    # Inconsistent wrist/radioulnar pair: f_x = (m - n)/(m^2 + n^2) minimises the residual.
    f = sensor_force_for_torques([0.0, 1.0, 1.0], q, GEOM)
    np.testing.assert_allclose(f, [(M - N) / (M**2 + N**2), 0.0, 0.0], atol=1e-10)


# --- handle weight, tare, streaming ----------------------------------------------------------


def test_handle_weight_in_sensor_frame():
    # alpha = -90 deg: forearm horizontal along +Y of {O}, sensor Y points down.
    w = 0.15 * 9.81
    np.testing.assert_allclose(handle_weight_in_sensor([-math.pi / 2, 0, 0], GEOM), [0.0, w, 0.0], atol=1e-15)
    np.testing.assert_allclose(handle_weight_in_sensor([0.0, 0.0, 0.0], GEOM), [0.0, 0.0, -w], atol=1e-15)


def test_weight_compensation_across_poses_gives_zero_for_unloaded_handle():
    rng = np.random.default_rng(11)
    bias = np.array([0.8, -1.2, 2.5])
    q0 = np.array([-1.2, 0.1, 0.2])
    conv = ForceTorqueConverter(GEOM).tare(bias + handle_weight_in_sensor(q0, GEOM), q0)
    np.testing.assert_allclose(conv.bias_, bias, atol=1e-14)
    Q = random_poses(rng, 60)
    F = np.array([bias + handle_weight_in_sensor(q, GEOM) for q in Q])
    np.testing.assert_allclose(conv.process_block(F, Q), 0.0, atol=1e-13)
    # Without compensation the handle's weight would show up as torque.
    assert np.abs(joint_torques_batch(F - bias, Q, GEOM)).max() > 0.05


def test_tare_at_rest_then_known_load_gives_the_loads_torques():
    rng = np.random.default_rng(12)
    bias = np.array([-0.4, 0.9, 1.7])
    Q_rest = np.array([-1.3, 0.0, 0.1]) + rng.normal(0, 0.01, (500, 3))
    noise = rng.normal(0, 0.05, (500, 3))
    noise -= noise.mean(axis=0)
    F_rest = np.array([bias + handle_weight_in_sensor(q, GEOM) for q in Q_rest]) + noise
    conv = ForceTorqueConverter(GEOM).tare(F_rest, Q_rest)
    np.testing.assert_allclose(conv.bias_, bias, atol=1e-12)
    q1 = np.array([-0.8, 0.3, -0.4])
    load = np.array([5.0, -12.0, 3.0])
    tau = conv.step(bias + handle_weight_in_sensor(q1, GEOM) + load, q1)
    np.testing.assert_allclose(tau, torque_matrix(q1, GEOM) @ load, atol=1e-12)
    conv.reset()
    np.testing.assert_allclose(conv.bias_, 0.0)


def test_step_equals_process_block_random_sizes_equals_batch():
    rng = np.random.default_rng(13)
    g = HandleGeometry(theta_rad=0.3, handle_mass_kg=0.4)
    n = 400
    Q = np.cumsum(rng.normal(0, 0.01, (n, 3)), axis=0) + np.array([-1.0, 0.0, 0.0])
    F = rng.normal(0, 10, (n, 3))
    conv = ForceTorqueConverter(g).tare(rng.normal(0, 1, (20, 3)), Q[0])
    stepped = np.array([conv.step(F[i], Q[i]) for i in range(n)])
    blocks, i = [], 0
    while i < n:
        k = int(rng.integers(1, 37))
        blocks.append(conv.process_block(F[i : i + k], Q[i : i + k]))
        i += k
    batch = forces_to_torques(F, Q, g, bias=conv.bias_)
    np.testing.assert_allclose(np.vstack(blocks), stepped, atol=0, rtol=0)
    np.testing.assert_allclose(batch, stepped, atol=0, rtol=0)


def test_kernel_with_packed_params():
    g = HandleGeometry(theta_rad=-0.2, handle_mass_kg=0.3, gravity_o=(0.0, 0.0, -9.8))
    bias = np.array([0.1, 0.2, 0.3])
    p = pack_params(g, bias)
    assert p.shape == (N_PARAMS,) and p.dtype == np.float64
    np.testing.assert_allclose(p, [0.25, 0.008, 0.075, -0.2, 0.1, 0.2, 0.3, 0.0, 0.0, -0.3 * 9.8])
    f, q, out = np.array([3.0, -1.0, 2.0]), np.array([-0.7, 0.2, 0.9]), np.empty(3)
    force_torque_tick(p, f, q, out)
    expected = torque_matrix(q, g) @ (f - bias - handle_weight_in_sensor(q, g))
    np.testing.assert_allclose(out, expected, atol=1e-14)
    np.testing.assert_allclose(forces_to_torques(f[None], q[None], g, bias=bias)[0], expected, atol=1e-14)


@pytest.mark.parametrize(
    "call",
    [
        lambda: joint_torques([1.0, 2.0], [0.0, 0.0, 0.0], GEOM),
        lambda: joint_torques_batch(np.zeros((4, 3)), np.zeros((3, 3)), GEOM),
        lambda: ForceTorqueConverter().tare(np.zeros((0, 3)), np.zeros(3)),
        lambda: ForceTorqueConverter().tare(np.full((2, 3), np.nan), np.zeros(3)),
        lambda: ForceTorqueConverter().process_block(np.zeros((5, 2)), np.zeros((5, 3))),
        lambda: pack_params(GEOM, [0.0, np.inf, 0.0]),
    ],
)
def test_bad_shapes_and_values_raise_user_input_error(call):
    with pytest.raises(UserInputError):
        call()
