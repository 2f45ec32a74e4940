import numpy as np
import pytest

from ewrehab.errors import UserInputError
from ewrehab.fusion.kalman import (KalmanFusion, fuse_forces, noise_for_gain, per_sample_gain,
                                   steady_state_gain)


@pytest.mark.parametrize("gain", [0.3, 0.4, 0.5, 0.6])
def test_per_sample_filter_converges_to_target_gain(gain):
    # period of one sample: the plain per-sample filter; start far from steady state
    kf = KalmanFusion(1000.0, gain=gain, period_ms=1.0, p0=100.0)
    for _ in range(200):
        kf.step([0.0], [0.0])
    assert abs(kf.gain_now[0] - gain) < 1e-6
    q, r = noise_for_gain(gain)
    assert abs(steady_state_gain(1.0, 1.0, q, r) - gain) < 1e-9


@pytest.mark.parametrize("gain", [0.3, 0.4, 0.5, 0.6])
def test_gain_per_fusion_period_converges(gain):
    kf = KalmanFusion(1000.0, gain=gain, period_ms=50.0, p0=0.0)
    for _ in range(5000):
        kf.step([0.0], [0.0])
    k = kf.gain_now[0]
    assert abs(1 - (1 - k) ** 50 - gain) < 1e-6
    assert abs(steady_state_gain(1.0, 1.0, kf.q, kf.r) - kf.sample_gain) < 1e-9


def test_unit_gain_reproduces_measurement_exactly():
    rng = np.random.default_rng(0)
    y = rng.normal(3.0, 2.0, 2000)
    f_emg = rng.normal(0.0, 5.0, 2000)
    np.testing.assert_array_equal(fuse_forces(f_emg, y, 1000.0, gain=1.0), y)


def test_fused_force_leads_a_delayed_measurement():
    fs = 1000.0
    t = np.arange(0, 2, 1 / fs)
    pulse = lambda t0: np.clip((t - t0) / 0.2, 0, 1) * 10.0  # ramp to 10 N
    y = pulse(0.5)          # measured force
    f_emg = pulse(0.44)     # sEMG estimate, 60 ms ahead
    fused = fuse_forces(f_emg, y, fs, gain=0.4, period_ms=50.0)
    naive = fuse_forces(f_emg, y, fs, gain=0.4, period_ms=1.0)
    cross = lambda s: t[np.argmax(s > 2.0)]
    lead = cross(y) - cross(fused)
    assert 0.030 < lead < 0.060          # most of the 60 ms reaches the fused signal
    assert cross(y) - cross(naive) < 0.003  # the naive per-sample design gives almost none


def test_streaming_equals_batch():
    rng = np.random.default_rng(3)
    y = rng.normal(size=(1000, 2))
    fe = rng.normal(size=(1000, 2))
    ref = fuse_forces(fe, y, 1000.0, gain=0.5)
    kf = KalmanFusion(1000.0, gain=0.5, n_channels=2)
    kf.reset(x0=y[0], f_emg0=fe[0])
    out, i = [], 0
    while i < 1000:
        n = int(rng.integers(1, 50))
        out.append(kf.process_block(fe[i:i + n], y[i:i + n]))
        i += n
    np.testing.assert_array_equal(np.vstack(out), ref)


def test_rejects_bad_gain():
    for bad in (0.0, -0.1, 1.5):
        with pytest.raises(UserInputError):
            per_sample_gain(bad, 50)
