"""The composed chain runs the stage kernels: its outputs equal the stages run one by one."""
import numpy as np
import pytest

from ewrehab.fusion.chain import ChainConfig, FusedChannel, IntentionChain
from ewrehab.fusion.intention import detect_intention
from ewrehab.fusion.kalman import KalmanFusion, kalman_tick
from ewrehab.sensing.emg_filter import filter_emg
from ewrehab.sensing.emg_force import QuadraticForceModel
from ewrehab.sensing.envelope import sliding_rms
from ewrehab.sensing.force_torque import ForceTorqueConverter, elbow_lever_m
from ewrehab.subject.virtual import VirtualSubject


@pytest.fixture(scope="module")
def rec():
    return VirtualSubject(seed=3).simulate(n_cycles=4)


def _model():
    m = QuadraticForceModel("biceps")
    m.coef_ = np.array([0.0, 2e4, 3e7])
    return m


def test_chain_equals_stages_in_sequence(rec):
    fs = rec.fs_hz
    cfg = ChainConfig()
    model = _model()
    chain = IntentionChain(cfg, [FusedChannel("elbow", [(0, model)])], n_emg=3, geometry=rec.geometry)
    rest = rec.t < rec.cycles[0][0] - 0.05
    chain.fit_rest(rec.emg[rest], rec.force_sensor[rest], rec.q[rest])
    out = chain.process_block(rec.emg, f_sensor=rec.force_sensor, q=rec.q)

    filt = filter_emg(rec.emg, fs, notch_hz=50.0)
    np.testing.assert_array_equal(out.emg_filtered, filt)
    rms = sliding_rms(filt, fs, cfg.rms_window_ms, cfg.envelope)
    np.testing.assert_array_equal(out.rms, rms)
    np.testing.assert_allclose(out.f_emg[:, 0], model.predict(rms[:, 0]), rtol=1e-12, atol=1e-12)
    tau = ForceTorqueConverter(rec.geometry).tare(rec.force_sensor[rest], rec.q[rest]).process_block(rec.force_sensor, rec.q)
    lever = np.array([elbow_lever_m(q, rec.geometry) for q in rec.q])
    np.testing.assert_allclose(out.f_measured[:, 0], tau[:, 0] / lever, rtol=1e-12, atol=1e-12)
    kf = KalmanFusion(fs, cfg.gain, cfg.fusion_period_ms)  # from rest, as the chain starts
    st = kf.state[0].copy()
    fused, prev = np.empty(len(out.fused)), 0.0
    for i, (fe, fm) in enumerate(zip(out.f_emg[:, 0], out.f_measured[:, 0])):
        # the biceps only pulls: a clearly negative (extension, < -1 N) measurement is passed, P held
        if fm >= -1.0:
            fused[i] = kalman_tick(st, kf.q, kf.r, fe - prev, fm)
        else:
            st[0] = fused[i] = fm
        prev = fe
    np.testing.assert_allclose(out.fused[:, 0], fused, rtol=1e-12, atol=1e-12)
    pos = out.f_measured[:, 0] > 2.0
    assert np.mean(np.abs(out.fused[pos, 0] - out.f_measured[pos, 0])) > 0.05  # fused where the biceps speaks
    intent, events = detect_intention(out.fused[:, 0], fs)
    np.testing.assert_array_equal(out.intent[:, 0], intent)
    assert [(e.kind, round(e.time_s, 9)) for e in chain.events[0]] == [(e.kind, round(e.time_s, 9)) for e in events]
    assert len(chain.events[0]) >= 8
    assert len(chain.segments) == 3 and len(chain.segments[0]) >= 1


def test_step_equals_random_blocks(rec):
    n = 3000
    cfg = ChainConfig(gain=0.5, min_duration_ms=10.0)
    chans = [FusedChannel("elbow", [(0, _model())]), FusedChannel("radioulnar", [(2, _model())], 2, 0.008, True)]
    a = IntentionChain(cfg, chans, n_emg=3, geometry=rec.geometry).fit_rest(rec.emg[:1500])
    b = IntentionChain(cfg, chans, n_emg=3, geometry=rec.geometry).fit_rest(rec.emg[:1500])
    ref = a.process_block(rec.emg[:n], f_sensor=rec.force_sensor[:n], q=rec.q[:n])
    rng = np.random.default_rng(0)
    i, fused = 0, []
    while i < n:
        k = 1 if rng.random() < 0.3 else int(rng.integers(2, 300))
        if k == 1:
            o = b.step(rec.emg[i], f_sensor=rec.force_sensor[i], q=rec.q[i])
            fused.append(o[b.layout["fused"]].reshape(1, -1).copy())
        else:
            o = b.process_block(rec.emg[i:i + k], f_sensor=rec.force_sensor[i:i + k], q=rec.q[i:i + k])
            fused.append(o.fused)
        i += k
    np.testing.assert_array_equal(np.vstack(fused)[:n], ref.fused)
    assert a.events == b.events and a.segments == b.segments


def test_measured_force_mode_and_unit_gain():
    rng = np.random.default_rng(1)
    emg = rng.normal(0, 1e-4, (2000, 1))
    force = np.abs(np.sin(np.arange(2000) / 200.0)) * 6
    chain = IntentionChain(ChainConfig(gain=1.0), [FusedChannel("f", [(0, _model())])], n_emg=1)
    out = chain.process_block(emg, f_measured=force.reshape(-1, 1))
    np.testing.assert_array_equal(out.fused[:, 0], force)


def test_channel_without_semg_passes_the_measurement_and_reports_levers(rec):
    cfg = ChainConfig(gain=0.4)
    chans = [FusedChannel("elbow", [(0, _model())]), FusedChannel("wrist", [], torque_row=1, lever_m=0.075)]
    chain = IntentionChain(cfg, chans, n_emg=3, geometry=rec.geometry)
    out = chain.process_block(rec.emg[:2000], f_sensor=rec.force_sensor[:2000], q=rec.q[:2000])
    np.testing.assert_array_equal(out.fused[:, 1], out.f_measured[:, 1])
    assert np.all(out.lever[:, 1] == 0.075)
    lever = np.array([elbow_lever_m(q, rec.geometry) for q in rec.q[:2000]])
    np.testing.assert_allclose(out.lever[:, 0], lever, rtol=1e-12)
    assert not np.array_equal(out.fused[:, 0], out.f_measured[:, 0])


def test_force_in_a_direction_no_muscle_produces_is_passed_unchanged():
    rng = np.random.default_rng(2)
    n = 4000
    force = 6 * np.sin(2 * np.pi * np.arange(n) / 1000.0)  # flexion and extension
    emg = rng.normal(0, 1e-4, (n, 1)) * (1 + (force > 0))[:, None]
    chain = IntentionChain(ChainConfig(gain=0.4), [FusedChannel("elbow", [(0, _model())])], n_emg=1)
    out = chain.process_block(emg, f_measured=force.reshape(-1, 1))
    ext = force < -1.0  # beyond half the 2 N threshold, in extension: the biceps has nothing to say
    np.testing.assert_array_equal(out.fused[ext, 0], force[ext])
    flex = force > 1.0
    assert np.mean(np.abs(out.fused[flex, 0] - force[flex])) > 0.05
