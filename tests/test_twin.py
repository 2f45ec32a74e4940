"""The compiled twin of the plant against MuJoCo: the exact Newton-Euler bias term, trajectories
under the same torques and disturbances (friction, cuff, limits and the hardware realism on),
stiction, and the plant interface it shares with ArmPlant."""

from __future__ import annotations

import numpy as np
import pytest

from ewrehab.errors import UserInputError
from ewrehab.plant.dynamics import N_DWS, ArmDynamics, PlantParams, bias_into_ws, coriolis_into, gravity_into, \
    realistic_params
from ewrehab.plant.mujoco_arm import O_F, O_Q, O_QDH, O_QDT, O_QH, O_QT, ArmPlant
from ewrehab.plant.twin import TwinPlant, make_plant

#: Stated agreement of the twin with MuJoCo over the 4 s excitation below (docs/plant.md): joint
#: angles within 0.2 deg (robot and human); velocities within 1 % of their peak 99 % of the time
#: and an RMS error under 4 % of their RMS (the largest differences are the impacts on the limits,
#: where the two soft-constraint solvers differ most).
Q_TOL_DEG, QD_TOL_P99, QD_TOL_RMS = 0.2, 0.01, 0.04


def test_newton_euler_bias_is_the_christoffel_coriolis_plus_gravity():
    par = ArmDynamics(realistic_params())._par
    rng = np.random.default_rng(4)
    ws = np.zeros((N_DWS, 3, 3))
    for _ in range(20):
        q, qd = rng.uniform(-1.6, 1.6, 3), rng.uniform(-6.0, 6.0, 3)
        C, G, b = np.zeros((3, 3)), np.zeros(3), np.zeros(3)
        coriolis_into(par, q, qd, C)
        gravity_into(par, q, G)
        bias_into_ws(par, q, qd, b, ws)
        np.testing.assert_allclose(b, C @ qd + G, rtol=0, atol=1e-8)


def _excitation(n: int, dt: float, seed: int = 0):
    """Motor, muscle and disturbance torques (n, 3) N*m that sweep every joint into its limits."""
    t = np.arange(n) * dt
    rng = np.random.default_rng(seed)
    tm = np.stack([3 * np.sin(2 * np.pi * 0.5 * t) - 2, 0.5 * np.sin(2 * np.pi * 0.7 * t),
                   0.3 * np.sin(2 * np.pi * 1.1 * t)], 1)
    tu = np.stack([2 * np.sin(2 * np.pi * 0.3 * t), 0.3 * np.cos(2 * np.pi * 0.9 * t),
                   0.2 * np.sin(2 * np.pi * 0.4 * t)], 1)
    return tm, tu, 0.2 * rng.standard_normal((n, 3))


def _run(plant, tm, tu, td):
    plant.reset()
    rows = []
    for i in range(len(tm)):
        o = plant.step_fast(tm[i], tu[i], td[i])
        rows.append(np.concatenate([o[O_QT], o[O_QH], o[O_QDT], o[O_QDH], o[O_Q], o[O_F]]))
    return np.asarray(rows)


@pytest.mark.parametrize("params", [PlantParams(), realistic_params()], ids=["ideal", "realistic"])
def test_twin_follows_mujoco_under_the_same_torques_and_disturbances(params):
    n = 4000
    tm, tu, td = _excitation(n, params.dt)
    ref = _run(ArmPlant(params, seed=3), tm, tu, td)
    twin = _run(TwinPlant(params, seed=3), tm, tu, td)
    q_ref, q_tw = ref[:, :6], twin[:, :6]
    assert np.ptp(q_ref[:, 1]) > np.radians(60)  # the wrist went from limit to limit
    assert np.degrees(np.abs(q_tw - q_ref).max()) < Q_TOL_DEG
    qd_ref, qd_tw = ref[:, 6:12], twin[:, 6:12]
    err = np.abs(qd_tw - qd_ref)
    assert np.all(np.percentile(err, 99, axis=0) < QD_TOL_P99 * np.abs(qd_ref).max(0))
    assert np.all(np.sqrt(np.mean(err ** 2, 0)) < QD_TOL_RMS * np.sqrt(np.mean(qd_ref ** 2, 0)))
    # the measured angle is the encoder count of the true one: it differs only where the true one does
    assert np.degrees(np.abs(twin[:, 12:15] - ref[:, 12:15]).max()) < Q_TOL_DEG


def test_twin_holds_by_friction_where_mujoco_does():
    """A torque below the Coulomb friction moves neither plant (no gravity on the load: q at rest)."""
    p = PlantParams(human_stiffness_nm_per_rad=(0.0, 0.0, 0.0))
    tm = np.tile([0.0, 0.1, 0.1], (500, 1))
    for plant in (ArmPlant(p), TwinPlant(p)):
        plant.reset(np.array([-np.pi / 2, 0.0, 0.0]))
        q0 = plant.state().q
        for row in tm:
            plant.step_fast(row, np.zeros(3))
        np.testing.assert_allclose(plant.state().q[1:], q0[1:], atol=1e-4)


def test_twin_is_seeded_and_checks_its_inputs_like_the_mujoco_plant():
    p = realistic_params()
    tm, tu, td = _excitation(300, p.dt, seed=1)
    a, b = _run(TwinPlant(p, seed=7), tm, tu, td), _run(TwinPlant(p, seed=7), tm, tu, td)
    np.testing.assert_array_equal(a, b)
    plant = TwinPlant(p)
    with pytest.raises(UserInputError):
        plant.step(np.zeros(2), np.zeros(3))
    with pytest.raises(UserInputError):
        plant.step(np.array([np.nan, 0.0, 0.0]), np.zeros(3))
    with pytest.raises(UserInputError):
        TwinPlant(p, seed=-1)


def test_make_plant_builds_either_plant_and_refuses_others():
    assert type(make_plant(PlantParams(), 1, "mujoco")) is ArmPlant
    assert type(make_plant(PlantParams(), 1, "twin")) is TwinPlant
    with pytest.raises(UserInputError, match="plant must be one of"):
        make_plant(PlantParams(), 1, "bullet")
