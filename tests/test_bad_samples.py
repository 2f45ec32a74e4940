"""Bad samples never move the robot: repaired sEMG, clamped force models, a consistent Kalman
covariance after a pass-through, validated model files, and shape checks before every kernel."""
import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from ewrehab.errors import UserInputError
from ewrehab.fusion.chain import ST_FALLBACK, ST_PASS, ChainConfig, FusedChannel, IntentionChain
from ewrehab.fusion.kalman import KalmanFusion
from ewrehab.sensing.emg_force import QuadraticForceModel

FS = 1000.0


def _pulses(n=6000, seed=0):
    """One-muscle recording: 1 s force pulses of 8 N and sEMG whose amplitude follows them, 20 ms ahead."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / FS
    force = 8.0 * np.clip(np.sin(2 * np.pi * 0.5 * t), 0, None) ** 2
    drive = np.roll(force, -20) / 8.0
    emg = rng.normal(0, 1, n) * (2e-5 + 3e-4 * drive)
    return emg, force


@pytest.fixture(scope="module")
def fitted():
    emg, force = _pulses()
    cfg = ChainConfig(gain=0.4)
    model = QuadraticForceModel().fit(cfg.emg_rms(emg), force)
    return cfg, model, emg, force


def _run(cfg, model, emg, force):
    chain = IntentionChain(cfg, [FusedChannel("elbow", [(0, model)])])
    return chain, chain.process_block(emg, f_measured=force)


def test_one_channel_is_the_default():
    _, model, emg, force = _fitted_parts()
    chain = IntentionChain(ChainConfig(), [FusedChannel("elbow", [(0, model)])])
    assert chain.n_emg == 1
    out = chain.process_block(emg[:500], f_measured=force[:500])  # flat (n,) arrays do for one channel
    assert out.fused.shape == (500, 1)


def _fitted_parts():
    emg, force = _pulses(3000)
    cfg = ChainConfig()
    return cfg, QuadraticForceModel().fit(cfg.emg_rms(emg), force), emg, force


@pytest.mark.parametrize("bad", [1e200, 5.0, np.nan, -np.inf])
def test_a_bad_semg_sample_is_repaired_flagged_and_forgotten(fitted, bad):
    cfg, model, emg, force = fitted
    i0 = 2200  # inside a pulse
    dirty = emg.copy()
    dirty[i0] = bad
    zeroed = emg.copy()
    zeroed[i0] = 0.0
    chain, out = _run(cfg, model, dirty, force)
    _, ref = _run(cfg, model, zeroed, force)
    _, clean = _run(cfg, model, emg, force)
    assert np.all(np.isfinite(out.fused)) and np.max(np.abs(out.fused)) <= np.max(np.abs(clean.fused)) + 0.01
    hold = chain.rms_n
    flagged = np.zeros(len(emg), bool)
    flagged[i0:i0 + hold] = True
    np.testing.assert_array_equal(out.emg_flag[:, 0], flagged)
    assert np.all(out.status[flagged, 0] & ST_FALLBACK) and not np.any(out.status[~flagged, 0] & ST_FALLBACK)
    np.testing.assert_array_equal(out.fused[flagged, 0], force[flagged])  # falls back to the measurement
    # the sEMG path never saw the bad value: it is the run with 0 V there, sample for sample
    np.testing.assert_array_equal(out.emg_filtered, ref.emg_filtered)
    np.testing.assert_array_equal(out.f_emg, ref.f_emg)
    # and the fused force returns to the clean run's once the flag has cleared
    late = slice(i0 + hold + 1000, None)
    assert np.max(np.abs(out.fused[late, 0] - clean.fused[late, 0])) < 1e-3
    assert chain.counts["emg_repaired"] == [1] and chain.counts["fallback"] == [hold]
    assert out.counts["emg_repaired"] == [1]


def test_an_in_range_burst_is_clamped_to_the_calibrated_range(fitted):
    cfg, model, emg, force = fitted
    burst = emg.copy()
    burst[2000:2300] += 0.02 * np.sin(np.arange(300) * 0.9)  # 20 mV of motion artefact: not flagged
    chain, out = _run(cfg, model, burst, force)
    _, f_lo, f_hi = model.limits()
    assert not out.emg_flag.any()
    assert out.f_emg.max() <= f_hi and f_hi < 1.3 * force.max()
    assert chain.counts["model_clamped"][0] > 100
    assert np.max(np.abs(out.fused)) <= f_hi + force.max()


def test_a_negative_a2_is_used_up_to_its_maximum_only():
    m = QuadraticForceModel()
    m.coef_ = np.array([0.0, 2e4, -1e7])  # maximum 10 N at 1 mV
    r = np.array([0.0, 5e-4, 1e-3, 2e-3, 1.0, 1e200, np.inf, np.nan])
    f = m.predict(r)
    assert np.all(np.isfinite(f)) and np.all(np.diff(f[:7]) >= 0)
    assert f[3] == pytest.approx(10.0) and f[6] == pytest.approx(10.0) and f[7] == 0.0


def test_a_fit_whose_force_falls_with_rms_or_is_not_finite_is_rejected(tmp_path):
    rms = np.linspace(1e-4, 1e-3, 200)
    with pytest.raises(UserInputError, match="falls"):
        QuadraticForceModel().fit(rms, 10 - 1e4 * rms - 1e6 * rms**2)
    with pytest.raises(UserInputError, match="not finite"):
        QuadraticForceModel().fit(rms, np.where(np.arange(200) % 60 == 0, 1e300, rms * 1e4))
    m = QuadraticForceModel()
    m.coef_ = np.array([np.nan, 1.0, 1.0])
    with pytest.raises(UserInputError):
        m.save(tmp_path / "m.json")
    assert not (tmp_path / "m.json").exists()


def test_the_gain_is_at_its_design_value_right_after_a_pass_through(fitted):
    cfg, model, _, _ = fitted
    chain = IntentionChain(cfg, [FusedChannel("elbow", [(0, model)])])
    design = KalmanFusion(FS, cfg.gain, cfg.fusion_period_ms).sample_gain
    for _ in range(200):  # extension: the biceps produces none of it, so the measurement passes
        o = chain.step(1e-5, f_measured=-5.0)
        assert int(o[chain.layout["status"]][0]) & ST_PASS and o[chain.layout["fused"]][0] == -5.0
    o = chain.step(1e-5, f_measured=0.5)
    assert not int(o[chain.layout["status"]][0]) & ST_PASS
    assert chain.kf_st[0, 2] == pytest.approx(design, rel=1e-9)
    assert o[chain.layout["fused"]][0] == pytest.approx(-5.0 + design * 5.5, abs=1e-6)  # no jump, design pull


def test_a_non_finite_measured_force_gives_no_intent_and_leaves_the_filter(fitted):
    cfg, model, emg, force = fitted
    f = force.copy()
    f[2100:2110] = np.nan
    chain, out = _run(cfg, model, emg, f)
    assert np.all(out.fused[2100:2110, 0] == 0.0) and np.all(np.isfinite(out.fused))
    assert chain.counts["bad_force"] == [10]
    _, clean = _run(cfg, model, emg, force)
    assert np.max(np.abs(out.fused[3500:, 0] - clean.fused[3500:, 0])) < 1e-3


@pytest.mark.parametrize("entry,needle", [
    ({"direction": 5}, "direction"),
    ({"direction": True}, "direction"),
    ({"rms_window_ms": "abc"}, "rms_window_ms"),
    ({"coef": [0, 1, "2"]}, "coef"),
    ({"coef": [0, 1]}, "coef"),
    ({"fs_hz": -1}, "fs_hz"),
    ({"muscle": 3}, "muscle"),
    ({"nonnegative": "yes"}, "nonnegative"),
    ({"rms_range_v": [1e-3, 1e-4]}, "rms_range_v"),
])
def test_model_files_are_validated_on_load(tmp_path, entry, needle):
    d = {"coef": [0.0, 1e4, 1e7], "muscle": "biceps_v"} | entry
    p = tmp_path / "m.json"
    p.write_text(json.dumps(d))
    with pytest.raises(UserInputError, match=needle) as e:
        QuadraticForceModel.load(p)
    assert "\n" not in str(e.value)


def test_model_files_with_nan_are_not_json(tmp_path):
    p = tmp_path / "m.json"
    p.write_text('{"coef": [0, NaN, 1]}')
    with pytest.raises(UserInputError, match="JSON"):
        QuadraticForceModel.load(p)


def test_a_model_keeps_its_range_through_a_file(tmp_path, fitted):
    _, model, _, _ = fitted
    model.save(tmp_path / "m.json")
    back = QuadraticForceModel.load(tmp_path / "m.json")
    np.testing.assert_array_equal(back.limits(), model.limits())


SHAPES_SCRIPT = textwrap.dedent("""
    import numpy as np
    from ewrehab.errors import UserInputError
    from ewrehab.fusion.chain import ChainConfig, FusedChannel, IntentionChain, robot_chain
    from ewrehab.fusion.intention import IntentionDetector, detect_intention
    from ewrehab.fusion.kalman import KalmanFusion, fuse_forces
    from ewrehab.sensing.emg_filter import EmgFilter, filter_emg
    from ewrehab.sensing.emg_force import QuadraticForceModel
    from ewrehab.sensing.envelope import MovingAverage, SlidingRms, moving_average, rms, sliding_rms
    from ewrehab.sensing.force_torque import (ForceTorqueConverter, HandleGeometry, forces_to_torques,
                                              joint_torques, joint_torques_batch)
    from ewrehab.sensing.segments import ActiveSegmentDetector, extract_segments

    m = QuadraticForceModel(); m.coef_ = np.array([0.0, 1e4, 1e7])
    one = IntentionChain(ChainConfig(), [FusedChannel("e", [(0, m)])])
    three = robot_chain(ChainConfig(), HandleGeometry(), m, m, m)
    seg = ActiveSegmentDetector(1000.0).fit(np.random.default_rng(0).normal(0, 1e-5, 2000))
    g = HandleGeometry()
    z3 = np.zeros(3)
    cases = {
        "chain1.step two emg": lambda: one.step(np.zeros(2), f_measured=np.zeros(1)),
        "chain1.step two forces": lambda: one.step(np.zeros(1), f_measured=np.zeros(2)),
        "chain1.step text": lambda: one.step("a", f_measured=np.zeros(1)),
        "chain3.step one emg": lambda: three.step(np.zeros(1), f_sensor=z3, q=z3),
        "chain3.step short sensor": lambda: three.step(np.zeros(3), f_sensor=np.zeros(2), q=z3),
        "chain3.step short q": lambda: three.step(np.zeros(3), f_sensor=z3, q=np.zeros(1)),
        "chain1.block rows differ": lambda: one.process_block(np.zeros((10, 1)), f_measured=np.zeros((9, 1))),
        "chain1.block two columns": lambda: one.process_block(np.zeros((10, 2)), f_measured=np.zeros((10, 1))),
        "chain3.block flat emg": lambda: three.process_block(np.zeros(30), f_sensor=np.zeros((10, 3))),
        "chain3.block sensor rows": lambda: three.process_block(np.zeros((10, 3)), f_sensor=np.zeros((9, 3))),
        "chain3.block q rows": lambda: three.process_block(np.zeros((10, 3)), f_sensor=np.zeros((10, 3)), q=np.zeros((4, 3))),
        "chain3.block complex": lambda: three.process_block(np.zeros((10, 3), complex), f_sensor=np.zeros((10, 3))),
        "chain3.fit_rest columns": lambda: three.fit_rest(np.zeros((3000, 2))),
        "chain1.reset f0": lambda: one.reset(np.zeros(3)),
        "kalman.step two": lambda: KalmanFusion(1000.0).step(np.zeros(2), np.zeros(2)),
        "kalman3.step one": lambda: KalmanFusion(1000.0, n_channels=3).step(np.zeros(1), np.zeros(1)),
        "kalman.block rows": lambda: KalmanFusion(1000.0).process_block(np.zeros(5), np.zeros(6)),
        "kalman3.block flat": lambda: KalmanFusion(1000.0, n_channels=3).process_block(np.zeros(9), np.zeros(9)),
        "fuse_forces rows": lambda: fuse_forces(np.zeros(5), np.zeros(6), 1000.0),
        "fuse_forces empty": lambda: fuse_forces(np.zeros(0), np.zeros(0), 1000.0),
        "filter.step short": lambda: EmgFilter(1000.0, 3).step(np.zeros(2)),
        "filter.block columns": lambda: EmgFilter(1000.0, 3).process_block(np.zeros((10, 2))),
        "filter_emg 3-D": lambda: filter_emg(np.zeros((4, 4, 4)), 1000.0),
        "filter_emg text": lambda: filter_emg(np.array(["a", "b"]), 1000.0),
        "ma.step short": lambda: MovingAverage(1000.0, 2).step(np.zeros(1)),
        "ma.block flat": lambda: MovingAverage(1000.0, 2).process_block(np.zeros(10)),
        "moving_average 3-D": lambda: moving_average(np.zeros((2, 2, 2)), 1000.0),
        "rms.step long": lambda: SlidingRms(1000.0, 1).step(np.zeros(2)),
        "rms.block columns": lambda: SlidingRms(1000.0, 2).process_block(np.zeros((10, 3))),
        "sliding_rms 3-D": lambda: sliding_rms(np.zeros((2, 2, 2)), 1000.0),
        "rms scalar": lambda: rms(1.0),
        "segments.step two": lambda: seg.step(np.zeros(2)),
        "segments.block columns": lambda: seg.process_block(np.zeros((10, 2))),
        "extract_segments columns": lambda: extract_segments(np.zeros((10, 2)), 1000.0, (0.0, 0.005)),
        "intention.step two": lambda: IntentionDetector(1000.0).step(np.zeros(2)),
        "intention.block columns": lambda: IntentionDetector(1000.0).process_block(np.zeros((10, 2))),
        "detect_intention columns": lambda: detect_intention(np.zeros((10, 2)), 1000.0),
        "ft.step short": lambda: ForceTorqueConverter(g).step(np.zeros(2), z3),
        "ft.block rows": lambda: ForceTorqueConverter(g).process_block(np.zeros((5, 3)), np.zeros((4, 3))),
        "ft.tare columns": lambda: ForceTorqueConverter(g).tare(np.zeros((5, 2)), z3),
        "joint_torques short": lambda: joint_torques(np.zeros(2), z3, g),
        "joint_torques_batch columns": lambda: joint_torques_batch(np.zeros((5, 2)), z3, g),
        "forces_to_torques text": lambda: forces_to_torques(np.array([["a"] * 3]), z3, g),
        "model.fit lengths": lambda: QuadraticForceModel().fit(np.zeros(30), np.zeros(31)),
        "model.predict text": lambda: m.predict(np.array(["a"])),
    }
    for name, call in cases.items():
        try:
            call()
        except UserInputError as e:
            assert "\\n" not in str(e), name
            print("ok", name)
        else:
            print("NO ERROR", name)
""")


def test_wrong_shapes_at_every_public_entry_point_are_one_line_errors():
    """In a subprocess: a segfault (numba does not bounds-check) fails this test, not the suite."""
    r = subprocess.run([sys.executable, "-c", SHAPES_SCRIPT], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, f"exit {r.returncode}\n{r.stdout[-2000:]}\n{r.stderr[-3000:]}"
    lines = r.stdout.splitlines()
    assert len(lines) == 45 and all(line.startswith("ok ") for line in lines), r.stdout


@pytest.mark.parametrize("edit,needle", [
    ({"fs_hz": 2000.0}, "calibrated at 2000 Hz"),
    ({"rms_window_ms": "abc"}, "rms_window_ms"),
    ({"direction": 5}, "direction"),
])
def test_fuse_refuses_a_bad_model_file_in_one_line(tmp_path, edit, needle):
    from typer.testing import CliRunner

    from ewrehab.cli import app

    emg, force = _pulses(4000)
    pd = pytest.importorskip("pandas")
    rec = tmp_path / "rec.csv"
    pd.DataFrame({"time_s": np.arange(4000) / FS, "biceps_v": emg, "force_n": force}).to_csv(rec, index=False)
    runner = CliRunner()
    model = tmp_path / "m.json"
    r = runner.invoke(app, ["calibrate", str(rec), "--emg", "biceps_v", "--force", "force_n", "--out", str(model)])
    assert r.exit_code == 0, r.output
    model.write_text(json.dumps(json.loads(model.read_text()) | edit))
    r = runner.invoke(app, ["fuse", str(rec), "--model", str(model), "--force", "force_n", "--out", str(tmp_path / "f.csv")])
    msg = r.stderr if r.stderr else r.output
    assert r.exit_code == 2 and needle in msg and len(msg.strip().splitlines()) == 1 and "Traceback" not in msg
