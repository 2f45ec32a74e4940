"""The MuJoCo plant: model, physics (gravity, energy, friction, saturation, cuff), the force
sensor round trip, the rigid-cuff dynamics models against MuJoCo, and substep convergence."""

from __future__ import annotations

import math
from importlib import resources

import mujoco
import numpy as np
import pytest

from ewrehab.plant.dynamics import (
    N_DWS,
    ArmDynamics,
    LinkParams,
    PlantParams,
    coriolis_into,
    coriolis_into_ws,
    gravity_into,
    gravity_into_ws,
    mass_into,
    mass_into_ws,
    nominal_model,
    true_model,
)
from ewrehab.plant.mujoco_arm import ArmPlant, PlantOutput, build_mjmodel
from ewrehab.control.types import JOINTS, JointState
from ewrehab.errors import UserInputError
from ewrehab.sensing.force_torque import (
    ForceTorqueConverter,
    HandleGeometry,
    handle_weight_in_sensor,
    sensor_force_for_torques,
)

G0 = 9.81
DEG = math.pi / 180.0
NO_GRAVITY = HandleGeometry(theta_rad=math.pi / 4, gravity_o=(0.0, 0.0, 0.0))
LOSSLESS = dict(
    coulomb_friction_nm=(0.0, 0.0, 0.0),
    viscous_damping_nms=(0.0, 0.0, 0.0),
    human_damping_nms=(0.0, 0.0, 0.0),
    cuff_damping_nms=(0.0, 0.0, 0.0),
)
Z3 = np.zeros(3)


def _random_poses(rng: np.random.Generator, n: int) -> np.ndarray:
    return np.column_stack([rng.uniform(-100, 0, n), rng.uniform(-35, 35, n), rng.uniform(-85, 85, n)]) * DEG


# --- the model -------------------------------------------------------------------------------


def test_model_loads_from_the_package_with_its_joints_and_actuators():
    xml = resources.files("ewrehab.plant") / "models" / "ewrehab_arm.xml"
    assert xml.is_file()
    m = mujoco.MjModel.from_xml_path(str(xml))
    names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, i) for i in range(m.njnt)]
    assert names == ["elbow", "wrist", "radioulnar", "h_elbow", "h_wrist", "h_radioulnar"]
    assert (m.nv, m.nu, m.ntendon) == (6, 3, 3)
    # axes X, Y, Z on both chains (order of force_torque: Rx(alpha) Ry(beta) Rz(gamma))
    np.testing.assert_array_equal(m.jnt_axis, np.tile(np.eye(3), (2, 1)))
    # the model the plant builds carries PlantParams
    p = PlantParams()
    pm = ArmPlant(p).model
    assert pm.opt.timestep == pytest.approx(p.dt / p.n_substeps)
    assert pm.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    np.testing.assert_allclose(pm.dof_armature[:3], np.square(p.gear_ratio) * np.asarray(p.rotor_inertia_kgm2))
    np.testing.assert_allclose(pm.dof_frictionloss[:3], p.coulomb_friction_nm)
    np.testing.assert_allclose(np.degrees(pm.jnt_range[:3]), p.joint_range_deg)
    np.testing.assert_allclose(pm.actuator_ctrlrange[:, 1], p.torque_limit_nm)
    np.testing.assert_allclose(pm.tendon_stiffness, p.cuff_stiffness_nm_per_rad)


def test_default_human_inertias_are_the_anthropometric_targets():
    """Forearm+hand about the elbow 0.077, hand about the wrist 0.003, about the forearm axis 0.0018."""
    p = PlantParams()
    plant = ArmPlant(p)
    d = plant.data
    M = np.zeros((6, 6))
    mujoco.mj_fullM(plant.model, d, M)  # at q = -80 deg, 0, 0; the human block has no armature
    Mh = M[3:, 3:]
    assert Mh[0, 0] == pytest.approx(0.077, rel=1e-3)
    assert Mh[1, 1] == pytest.approx(0.003, rel=1e-3)
    assert Mh[2, 2] == pytest.approx(0.0018, rel=1e-3)
    np.testing.assert_allclose(M[:3, 3:], 0.0)  # parallel chains: coupled only through the cuff


# --- physics ---------------------------------------------------------------------------------


def test_gravity_torque_at_horizontal_forearm_is_sum_of_m_g_l():
    p = PlantParams()
    g = p.geometry
    h = g.h_m
    links = [
        (p.robot_links[0].mass_kg, p.robot_links[0].com_m[2]),
        (p.robot_links[1].mass_kg, h + p.robot_links[1].com_m[2]),
        (p.robot_links[2].mass_kg, h + p.robot_links[2].com_m[2]),
        (g.handle_mass_kg, h + g.m_m),
        (p.human_forearm.mass_kg, p.human_forearm.com_m[2]),
        (p.human_hand.mass_kg, h + p.human_hand.com_m[2]),
    ]
    expected_elbow = G0 * sum(m * l for m, l in links)
    # the handle sits n off the forearm axis at angle theta: its weight twists the radioulnar joint
    expected = np.array([expected_elbow, 0.0, g.n_m * math.sin(g.theta_rad) * g.handle_mass_kg * G0])
    q = np.array([-90.0 * DEG, 0.0, 0.0])
    np.testing.assert_allclose(true_model(p).gravity(q), expected, atol=1e-12)
    assert expected_elbow == pytest.approx(8.18, abs=0.01)
    # MuJoCo, on the coupled model with the cuff relaxed: robot + human gravity torques
    plant = ArmPlant(p)
    plant.reset(q)
    bias = plant.data.qfrc_bias
    np.testing.assert_allclose(bias[:3] + bias[3:], expected, atol=1e-12)


def _energy_run(seconds: float, **kw) -> np.ndarray:
    plant = ArmPlant(PlantParams(joint_range_deg=((-300.0, 0.0), (-35.0, 35.0), (-85.0, 85.0)), **kw))
    m, d = plant.model, plant.data
    plant.reset(np.array([-120.0, 15.0, 30.0]) * DEG)
    out = np.empty((int(seconds * 1000), 2))
    for k in range(len(out)):
        plant.step(Z3, Z3)
        mujoco.mj_energyPos(m, d)
        mujoco.mj_energyVel(m, d)
        out[k] = d.energy
    return out  # columns: potential (gravity + springs), kinetic; J


def test_free_swing_conserves_energy_without_friction_and_loses_it_with():
    """Released at elbow -120 deg (joint range widened so it swings about hanging down)."""
    lossless = _energy_run(3.0, **LOSSLESS)
    total = lossless.sum(axis=1)
    ke_max = lossless[:, 1].max()
    assert ke_max > 1.0  # J: it really swings
    assert np.ptp(total) < 0.01 * ke_max  # semi-implicit Euler: a bounded ripple (halves with the substep)
    assert abs(total[-1] - total[0]) < 0.002 * ke_max  # and no drift
    lossy = _energy_run(3.0).sum(axis=1)
    assert lossy[0] == pytest.approx(total[0], abs=1e-4)
    assert total[-1] - lossy[-1] > 0.5 * ke_max  # most of the swing is gone
    assert np.diff(lossy).max() < 1e-5  # never gains energy (beyond round-off of the solver)


def test_torque_saturation_clips_the_command_and_the_motion_matches_the_limit():
    p = PlantParams()
    lim = np.asarray(p.torque_limit_nm)
    big = np.array([100.0, -100.0, 50.0])
    a, b = ArmPlant(p), ArmPlant(p)
    for _ in range(200):
        oa = a.step(big, Z3)
        ob = b.step(np.sign(big) * lim, Z3)
    np.testing.assert_array_equal(oa.tau_motor_applied, [30.0, -8.0, 8.0])
    np.testing.assert_array_equal(oa.q, ob.q)
    np.testing.assert_array_equal(a.data.ctrl, [30.0, -8.0, 8.0])
    small = np.array([1.0, -0.5, 0.25])
    assert np.array_equal(a.step(small, Z3).tau_motor_applied, small)


def test_torque_below_coulomb_friction_does_not_move_the_robot():
    p = PlantParams(geometry=NO_GRAVITY, human_stiffness_nm_per_rad=(0.0, 0.0, 0.0))
    fc = np.asarray(p.coulomb_friction_nm)
    q0 = np.array([-60.0, 10.0, 20.0]) * DEG
    for frac, moves in ((0.8, False), (-0.8, False), (1.2, True)):
        plant = ArmPlant(p)
        plant.reset(q0)
        for _ in range(1000):
            out = plant.step(frac * fc, Z3)
        dq = np.abs(out.q - q0)
        if moves:
            assert np.all(dq > 0.05), dq
        else:
            assert np.all(dq < 1e-5), dq
            assert np.all(np.abs(out.qd) < 1e-5)


def test_cuff_torque_is_k_dq_plus_b_dqd_and_is_what_mujoco_applies():
    p = PlantParams()
    k, b = np.asarray(p.cuff_stiffness_nm_per_rad), np.asarray(p.cuff_damping_nms)
    plant = ArmPlant(p)
    plant.reset(np.array([-70.0, 5.0, 10.0]) * DEG)
    for i in range(300):
        out = plant.step(np.array([2.0, 0.3, -0.2]), np.array([3.0 * math.sin(i / 40), 0.2, 0.1]))
    dq, dqd = out.q_human - out.q, out.qd_human - out.qd
    assert np.all(np.abs(dqd) > 1e-4)  # a dynamic moment: the damping term matters
    np.testing.assert_allclose(out.tau_cuff, k * dq + b * dqd, rtol=1e-12, atol=1e-15)
    # MuJoCo's passive force on the robot joints = cuff torque - robot viscous damping
    d = plant.data
    mujoco.mj_forward(plant.model, d)  # derived quantities at the state after the tick
    np.testing.assert_allclose(d.ten_length, dq, atol=1e-15)
    robot_damping = -np.asarray(p.viscous_damping_nms) * out.qd
    np.testing.assert_allclose(d.qfrc_passive[:3], out.tau_cuff + robot_damping, rtol=1e-10, atol=1e-13)


def test_static_cuff_deflection_carries_the_muscle_torque():
    """Robot held by friction, no gravity, no passive arm stiffness: the arm settles where the
    cuff spring balances the muscle, dq = tau_muscle / k and tau_cuff = tau_muscle."""
    p = PlantParams(
        geometry=NO_GRAVITY, human_stiffness_nm_per_rad=(0.0, 0.0, 0.0), coulomb_friction_nm=(5.0, 2.0, 2.0)
    )
    k = np.asarray(p.cuff_stiffness_nm_per_rad)
    tau_mus = np.array([1.5, 0.3, -0.2])
    plant = ArmPlant(p)
    q0 = np.array([-60.0, 0.0, 0.0]) * DEG
    plant.reset(q0)
    for _ in range(3000):
        out = plant.step(Z3, tau_mus)
    np.testing.assert_allclose(out.q, q0, atol=2e-5)  # the friction constraint's creep
    np.testing.assert_allclose(out.q_human - out.q, tau_mus / k, rtol=1e-4)
    np.testing.assert_allclose(out.tau_cuff, tau_mus, rtol=1e-4)


def test_disturbance_acts_on_the_robot_joints():
    p = PlantParams(geometry=NO_GRAVITY)
    a, b = ArmPlant(p), ArmPlant(p)
    tau = np.array([3.0, 0.5, -0.5])
    for _ in range(100):
        oa = a.step(tau, Z3)
        ob = b.step(Z3, Z3, tau)
    np.testing.assert_allclose(oa.q, ob.q, atol=1e-12)  # motor torque and disturbance enter alike
    np.testing.assert_array_equal(ob.tau_motor_applied, Z3)


# --- the force sensor ------------------------------------------------------------------------


def test_sensor_reading_is_sensor_force_for_torques_plus_handle_weight_and_bias():
    bias = np.array([0.3, -0.2, 0.5])
    p = PlantParams(sensor_bias_n=tuple(bias))
    g = p.geometry
    plant = ArmPlant(p)
    rng = np.random.default_rng(3)
    poses = _random_poses(rng, 40)
    poses[:2, 2] = [math.pi / 4, -math.pi / 4]  # phi = gamma + theta = pi/2, 0: T singular
    for q in poses:
        tau = rng.normal(0.0, 2.0, 3)
        want = sensor_force_for_torques(tau, q, g) + handle_weight_in_sensor(q, g) + bias
        np.testing.assert_allclose(plant.sensor_reading(tau, q), want, rtol=1e-9, atol=1e-9)


def test_converter_tared_at_rest_recovers_the_cuff_torques():
    bias = (0.4, -0.3, 0.2)
    p = PlantParams(sensor_bias_n=bias)
    plant = ArmPlant(p)
    q_rest = np.array([-80.0, 0.0, 0.0]) * DEG
    conv = ForceTorqueConverter(p.geometry)
    conv.tare(np.array([plant.sensor_reading(Z3, q_rest) for _ in range(5)]), q_rest)  # unloaded handle
    np.testing.assert_allclose(conv.bias_, bias, atol=1e-12)
    out = plant.reset(q_rest)
    dyn = true_model(p)
    worst, n = 0.0, 0
    for i in range(1500):
        t = i * plant.dt
        mus = np.array([4.0 * math.sin(2 * t), 0.4 * math.sin(3 * t), 0.5 * math.sin(1.5 * t)])
        out = plant.step(dyn.gravity(out.q), mus)
        phi = (out.q[2] + p.geometry.theta_rad) % (math.pi / 2)
        if 0.05 < phi < math.pi / 2 - 0.05:  # T regular away from phi = k pi/2
            worst = max(worst, float(np.abs(conv.step(out.f_sensor, out.q) - out.tau_cuff).max()))
            n += 1
    assert n > 1000
    assert worst < 1e-6
    assert np.abs(out.tau_cuff).max() > 0.1


def test_sensor_noise_is_seeded_gaussian_and_quantised():
    q = np.array([-70.0, 5.0, 10.0]) * DEG
    p = PlantParams(sensor_noise_n=0.1)
    a, b, c = ArmPlant(p, seed=1), ArmPlant(p, seed=1), ArmPlant(p, seed=2)
    ra = np.array([a.sensor_reading(Z3, q) for _ in range(5000)])
    rb = np.array([b.sensor_reading(Z3, q) for _ in range(5000)])
    rc = np.array([c.sensor_reading(Z3, q) for _ in range(5000)])
    np.testing.assert_array_equal(ra, rb)
    assert not np.allclose(ra, rc)
    clean = handle_weight_in_sensor(q, p.geometry)
    np.testing.assert_allclose(ra.mean(axis=0), clean, atol=0.01)
    np.testing.assert_allclose(ra.std(axis=0), 0.1, rtol=0.05)
    # reset replays the noise stream
    a.reset()
    first = [a.step(Z3, Z3).f_sensor for _ in range(3)]
    a.reset()
    np.testing.assert_array_equal(first, [a.step(Z3, Z3).f_sensor for _ in range(3)])
    res = 0.02
    qp = ArmPlant(PlantParams(sensor_resolution_n=res, sensor_noise_n=0.05))
    r = np.array([qp.sensor_reading(Z3, q) for _ in range(200)])
    np.testing.assert_allclose(r / res, np.round(r / res), atol=1e-9)


# --- dynamics models -------------------------------------------------------------------------


def test_true_model_matches_mujoco_on_the_rigid_copy():
    p = PlantParams()
    dyn = true_model(p)
    assert all(callable(getattr(dyn, name, None)) for name in ("mass", "coriolis", "gravity"))  # DynamicsModel
    rigid = build_mjmodel(p, rigid=True)
    assert (rigid.nv, rigid.ntendon) == (3, 0)
    d = mujoco.MjData(rigid)
    full = ArmPlant(p)
    rng = np.random.default_rng(7)
    Mf = np.zeros((6, 6))
    for q in _random_poses(rng, 25):
        qd = rng.uniform(-3.0, 3.0, 3)
        d.qpos[:], d.qvel[:] = q, qd
        mujoco.mj_forward(rigid, d)
        M = np.zeros((3, 3))
        mujoco.mj_fullM(rigid, d, M)
        np.testing.assert_allclose(dyn.mass(q), M, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(dyn.coriolis(q, qd) @ qd + dyn.gravity(q), d.qfrc_bias, rtol=1e-9, atol=1e-9)
        d.qvel[:] = 0.0
        mujoco.mj_forward(rigid, d)
        np.testing.assert_allclose(dyn.gravity(q), d.qfrc_bias, rtol=1e-12, atol=1e-12)
        # and the coupled plant with the cuff relaxed: M = robot block + human block
        full.data.qpos[:3] = full.data.qpos[3:] = q
        mujoco.mj_forward(full.model, full.data)
        mujoco.mj_fullM(full.model, full.data, Mf)
        np.testing.assert_allclose(Mf[:3, :3] + Mf[3:, 3:], M, rtol=1e-12, atol=1e-14)


def test_coriolis_is_the_christoffel_form():
    dyn = true_model()
    rng = np.random.default_rng(11)
    for q in _random_poses(rng, 10):
        qd = rng.uniform(-2.0, 2.0, 3)
        h = 1e-6
        Mdot = (dyn.mass(q + h * qd) - dyn.mass(q - h * qd)) / (2 * h)
        S = Mdot - 2.0 * dyn.coriolis(q, qd)
        np.testing.assert_allclose(S, -S.T, atol=1e-8)
        assert np.all(np.linalg.eigvalsh(dyn.mass(q)) > 0.0)
        np.testing.assert_allclose(dyn.mass(q + np.array([0.7, 0.0, 0.0])), dyn.mass(q), atol=1e-15)


def test_nominal_model_differs_by_the_configured_error():
    p = PlantParams()
    true = true_model(p)
    nom = nominal_model(0.2, seed=0, params=p)
    assert isinstance(nom, ArmDynamics) and len(nom.scale) == len(ArmDynamics.parameter_names) == 45
    assert np.all(np.abs(nom.scale - 1.0) <= 0.2) and np.abs(nom.scale - 1.0).max() > 0.18
    nz = true.theta != 0.0
    np.testing.assert_allclose(nom.theta[nz] / true.theta[nz], nom.scale[nz], rtol=1e-12)
    np.testing.assert_array_equal(nominal_model(0.2, seed=0, params=p).scale, nom.scale)
    assert not np.array_equal(nominal_model(0.2, seed=1, params=p).scale, nom.scale)
    q, qd = np.array([-1.0, 0.3, 0.4]), np.array([0.5, -1.0, 2.0])
    rel = np.abs(nom.mass(q) - true.mass(q)).max() / np.abs(true.mass(q)).max()
    assert 0.01 < rel < 0.5
    assert np.all(np.linalg.eigvalsh(nom.mass(q)) > 0.0)
    # fixed scale: every parameter x (1 + error), so M, C, G are exactly that multiple
    for e in (0.2, -0.2):
        s = nominal_model(e, params=p, mode="scale")
        np.testing.assert_allclose(s.mass(q), (1 + e) * true.mass(q), rtol=1e-12)
        np.testing.assert_allclose(s.gravity(q), (1 + e) * true.gravity(q), rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(s.coriolis(q, qd), (1 + e) * true.coriolis(q, qd), rtol=1e-6, atol=1e-12)
    np.testing.assert_array_equal(nominal_model(0.0, params=p).mass(q), true.mass(q))
    for bad in (dict(error=1.5), dict(error=-0.1), dict(seed=-1), dict(mode="gauss")):
        with pytest.raises(UserInputError):
            nominal_model(**{"params": p, **bad})


# --- integration -----------------------------------------------------------------------------


def _trajectory(n_substeps: int, seconds: float = 2.0) -> np.ndarray:
    p = PlantParams(n_substeps=n_substeps)
    plant = ArmPlant(p)
    plant.reset(np.array([-60.0, 10.0, 20.0]) * DEG)
    dyn = true_model(p)
    out = np.empty((int(seconds * 1000), 6))
    q = plant.state().q
    for k in range(len(out)):
        t = k * plant.dt
        w = 2 * math.pi * t
        tau = 0.9 * dyn.gravity(q) + np.array([1.5 * math.sin(0.7 * w), 0.3 * math.sin(1.3 * w), 0.3 * math.cos(w)])
        mus = np.array([math.sin(2 * math.pi * 0.5 * t), 0.1, -0.2 * math.sin(3 * t)])
        o = plant.step(tau, mus)
        q = o.q
        out[k, :3], out[k, 3:] = o.q, o.q_human
    return out


def test_halving_the_substep_changes_a_2s_trajectory_by_little():
    q2, q4, q8 = (_trajectory(n) for n in (2, 4, 8))
    assert np.ptp(q2[:, 0]) > 0.3  # the elbow moves through tens of degrees
    d24 = np.abs(q2 - q4).max()
    d48 = np.abs(q4 - q8).max()
    assert d24 < 1e-3  # rad: default 0.5 ms vs 0.25 ms substeps
    assert d48 < 0.7 * d24  # first-order convergence


# --- API -------------------------------------------------------------------------------------


def test_step_api_state_and_time():
    plant = ArmPlant()
    assert plant.dt == 1e-3
    out = plant.step([0.0, 0.0, 0.0], (0.0, 0.0, 0.0), None)
    assert isinstance(out, PlantOutput) and out.t == pytest.approx(1e-3)
    st = plant.state()
    assert isinstance(st, JointState)
    np.testing.assert_array_equal(st.q, out.q)
    st.q[0] = 99.0  # a copy
    assert plant.state().q[0] != 99.0
    first = out.q.copy()
    plant.step(Z3, Z3)
    np.testing.assert_array_equal(out.q, first)  # outputs are not overwritten by later ticks
    assert plant.reset(np.array([-45.0, 0.0, 0.0]) * DEG).t == 0.0 and plant.t == 0.0
    with pytest.raises(UserInputError):
        plant.step(np.zeros(2), Z3)
    with pytest.raises(UserInputError):
        plant.step(Z3, np.array([np.nan, 0.0, 0.0]))
    with pytest.raises(UserInputError):
        plant.reset(np.array([10.0, 0.0, 0.0]) * DEG)  # beyond the elbow's mechanical limit
    with pytest.raises(UserInputError):
        ArmPlant(seed=-1)
    assert JOINTS == ("elbow", "wrist", "radioulnar")


@pytest.mark.parametrize(
    "bad",
    [
        dict(human_hand=dict(mass_kg=-0.4, inertia_kgm2=(1e-3, 1e-3, 1e-3))),
        dict(human_forearm=dict(mass_kg=1.1, inertia_kgm2=(-1e-3, 1e-3, 1e-3))),
        dict(rotor_inertia_kgm2=(-1e-5, 0.0, 0.0)),
        dict(coulomb_friction_nm=(-0.1, 0.0, 0.0)),
        dict(cuff_stiffness_nm_per_rad=(0.0, 5.0, 5.0)),
        dict(torque_limit_nm=(30.0, -1.0, 8.0)),
        dict(joint_range_deg=((0.0, -100.0), (-35.0, 35.0), (-85.0, 85.0))),
        dict(fs_hz=0.0),
        dict(n_substeps=0),
        dict(geometry=dict(h_m=-0.25)),
    ],
)
def test_plant_params_reject_bad_values(bad):
    with pytest.raises(UserInputError):
        PlantParams(**bad)


def test_link_params_reject_negative_mass_inertia_and_non_rigid_inertia():
    with pytest.raises(UserInputError):
        LinkParams(mass_kg=-1.0, inertia_kgm2=(1e-3, 1e-3, 1e-3))
    with pytest.raises(UserInputError):
        LinkParams(mass_kg=1.0, inertia_kgm2=(1e-3, -1e-3, 1e-3))
    with pytest.raises(UserInputError):
        LinkParams(mass_kg=1.0, inertia_kgm2=(1e-3, 1e-3, 3e-3))  # triangle inequality
    with pytest.raises(UserInputError):
        LinkParams(mass_kg=1.0, com_m=(0.0, 0.0, 250.0), inertia_kgm2=(1e-3, 1e-3, 1e-3))  # mm?


def test_dynamics_kernels_with_scratch_equal_the_allocating_ones():
    par = nominal_model(0.2, seed=3)._par
    ws = np.full((N_DWS, 3, 3), np.nan)  # dirty scratch, reused across kernels and calls
    rng = np.random.default_rng(7)
    for _ in range(200):
        q, qd = rng.uniform(-2.0, 2.0, 3), rng.normal(0.0, 3.0, 3)
        for alloc, scratch, args, shape in ((mass_into, mass_into_ws, (q,), (3, 3)),
                                            (coriolis_into, coriolis_into_ws, (q, qd), (3, 3)),
                                            (gravity_into, gravity_into_ws, (q,), (3,))):
            a, b = np.empty(shape), np.empty(shape)
            alloc(par, *args, a)
            scratch(par, *args, b, ws)
            np.testing.assert_array_equal(a, b)


def test_step_fast_is_step_without_the_copies():
    p = PlantParams(sensor_noise_n=0.3, sensor_resolution_n=0.01)
    a, b = ArmPlant(p, seed=5), ArmPlant(p, seed=5)
    rng = np.random.default_rng(2)
    kept, buf = [], None
    for i in range(4200):  # across a refill of the 4096-row noise block
        tm, tmus = rng.normal(0.0, 2.0, 3), rng.normal(0.0, 0.5, 3)
        td = rng.normal(0.0, 0.1, 3) if i % 3 else None
        out = a.step(tm, tmus, td)
        o = b.step_fast(tm, tmus, td)
        assert buf is None or o is buf  # one reused buffer
        buf = o
        np.testing.assert_array_equal(o, np.array([out.q, out.qd, out.q_human, out.qd_human, out.tau_cuff, out.f_sensor,
                                                   out.tau_motor_applied, out.q_true, out.qd_true]))
        assert b.t == out.t
        kept.append((out, out.f_sensor.copy()))
    assert all(np.array_equal(out.f_sensor, f) for out, f in kept)  # step's arrays are the caller's
