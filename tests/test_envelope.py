"""Rectified moving average (Eqs 14-15) and RMS (Eq 16) against plain numpy references."""

import numpy as np
import pytest
from numba import njit

from ewrehab.errors import UserInputError
from ewrehab.sensing.envelope import (
    MA_FRAME,
    MovingAverage,
    SlidingRms,
    moving_average,
    moving_average_state,
    moving_average_tick,
    ms_to_samples,
    rms,
    sliding_rms,
    sliding_rms_state,
    sliding_rms_tick,
)

RATES = [500.0, 1000.0, 1926.0, 2000.0]


def _signal(n, channels=2, seed=0):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(n, channels)) * 1e-4 + 2e-5  # a small DC so rectification matters


def _ref_sliding_mean(x, w):
    """Mean of |x| over the last w samples, fewer at the start (explicit window loop)."""
    out = np.empty_like(x)
    for i in range(len(x)):
        out[i] = np.mean(np.abs(x[max(0, i - w + 1) : i + 1]), axis=0)
    return out


def _ref_frames(x, w, s):
    """Eq 15 corrected: frames of w samples every s samples, via np.convolve."""
    full = np.stack([np.convolve(np.abs(x[:, c]), np.ones(w) / w, mode="valid") for c in range(x.shape[1])], 1)
    return np.arange(w - 1, len(x), s), full[::s]


def _ref_sliding_rms(x, w):
    out = np.empty_like(x)
    for i in range(len(x)):
        seg = x[max(0, i - w + 1) : i + 1]
        out[i] = np.sqrt(np.sum(seg**2, axis=0) / max(len(seg) - 1, 1))
    return out


@pytest.mark.parametrize("fs", RATES)
def test_window_and_step_in_samples_follow_the_rate(fs):
    ma = MovingAverage(fs, 1)
    assert ma.window_n == int(np.floor(0.1 * fs + 0.5))
    assert ma.step_n == int(np.floor(0.05 * fs + 0.5))


def test_ms_to_samples_rounds_to_nearest_and_rejects_bad_values():
    assert ms_to_samples(100, 1926.0, "w") == 193  # 192.6
    assert ms_to_samples(50, 1926.0, "s") == 96  # 96.3
    with pytest.raises(UserInputError):
        ms_to_samples(0.1, 1000.0, "w")  # 0.1 sample
    with pytest.raises(UserInputError):
        ms_to_samples(100, 0.0, "w")
    with pytest.raises(UserInputError):
        ms_to_samples(-5, 1000.0, "w")


@pytest.mark.parametrize("fs", RATES)
def test_moving_average_matches_numpy(fs):
    x = _signal(int(1.3 * fs))
    res = moving_average(x, fs)
    w, s = MovingAverage(fs).window_n, MovingAverage(fs).step_n
    np.testing.assert_allclose(res.values, _ref_sliding_mean(x, w), rtol=1e-12, atol=1e-18)
    idx, frames = _ref_frames(x, w, s)
    np.testing.assert_array_equal(res.frame_index, idx)
    np.testing.assert_allclose(res.frame_values, frames, rtol=1e-12, atol=1e-18)


def test_moving_average_frame_count_is_eq15_range():
    # Eq 15 frames start at i = m*step, i < N - W + 1  ->  floor((N - W) / step) + 1 frames.
    fs, n = 1000.0, 1234
    res = moving_average(np.ones(n), fs)
    assert len(res.frame_index) == (n - 100) // 50 + 1
    np.testing.assert_allclose(res.frame_values, 1.0)


def test_moving_average_1d_batch_keeps_shape():
    x = _signal(700, 1)[:, 0]
    res = moving_average(x, 1000.0)
    assert res.values.shape == (700,) and res.frame_values.shape == (len(res.frame_index),)
    np.testing.assert_allclose(res.frame_values, res.values[res.frame_index])


@pytest.mark.parametrize("fs", RATES)
def test_moving_average_step_equals_block_equals_batch(fs):
    x = _signal(int(0.9 * fs), 3, seed=1)
    batch = moving_average(x, fs, window_ms=40.0, step_ms=15.0)

    ma = MovingAverage(fs, 3, window_ms=40.0, step_ms=15.0)
    stepped, frames = [], []
    for i, xi in enumerate(x):
        stepped.append(ma.step(xi))
        if ma.frame_ready:
            frames.append(i)
    np.testing.assert_array_equal(np.array(stepped), batch.values)
    np.testing.assert_array_equal(frames, batch.frame_index)

    rng = np.random.default_rng(2)
    ma = MovingAverage(fs, 3, window_ms=40.0, step_ms=15.0)
    vals, idx, fv, i = [], [], [], 0
    while i < len(x):
        n = int(rng.integers(0, 90))
        r = ma.process_block(x[i : i + n])
        vals.append(r.values)
        idx.append(r.frame_index)
        fv.append(r.frame_values)
        i += n
    np.testing.assert_array_equal(np.concatenate(vals), batch.values)
    np.testing.assert_array_equal(np.concatenate(idx), batch.frame_index)
    np.testing.assert_array_equal(np.concatenate(fv), batch.frame_values)


def test_moving_average_reset_restarts():
    x = _signal(400)
    ma = MovingAverage(1000.0, 2)
    first = ma.process_block(x)
    ma.reset()
    again = ma.process_block(x)
    np.testing.assert_array_equal(first.values, again.values)
    np.testing.assert_array_equal(first.frame_index, again.frame_index)


def test_moving_average_rejects_wrong_channel_count():
    with pytest.raises(UserInputError):
        MovingAverage(1000.0, 2).process_block(np.zeros((10, 3)))


@pytest.mark.parametrize("fs", RATES)
def test_sliding_rms_matches_explicit_window_with_n_minus_1(fs):
    x = _signal(int(0.6 * fs))
    got = sliding_rms(x, fs)
    w = SlidingRms(fs).window_n
    np.testing.assert_allclose(got, _ref_sliding_rms(x, w), rtol=1e-12, atol=1e-18)
    # once the window is full it is Eq 16 on the last window
    np.testing.assert_allclose(got[-1], rms(x[-w:]), rtol=1e-12)


def test_sliding_rms_first_samples_use_what_is_there():
    got = sliding_rms(np.array([3.0, 4.0, 0.0]), 1000.0, window_ms=10.0)
    np.testing.assert_allclose(got, [3.0, 5.0, 5.0 / np.sqrt(2.0)])


def test_sliding_rms_step_equals_block_equals_batch():
    fs = 1926.0
    x = _signal(1500, 2, seed=3)
    batch = sliding_rms(x, fs, window_ms=30.0)
    r = SlidingRms(fs, 2, window_ms=30.0)
    np.testing.assert_array_equal(np.array([r.step(xi) for xi in x]), batch)
    r.reset()
    rng = np.random.default_rng(4)
    cuts = np.sort(rng.integers(0, len(x), 12))
    out = np.concatenate([r.process_block(b) for b in np.split(x, cuts)])
    np.testing.assert_array_equal(out, batch)


def test_rms_is_eq16():
    x = np.array([1.0, -2.0, 2.0])
    assert rms(x) == pytest.approx(np.sqrt(9.0 / 2.0))
    np.testing.assert_allclose(rms(np.c_[x, 2 * x]), [np.sqrt(4.5), 2 * np.sqrt(4.5)])
    with pytest.raises(UserInputError):
        rms(np.array([1.0]))


def test_long_run_round_off_stays_bounded():
    # Large values followed by tiny ones: a plain running sum would keep ~1e-10 of round-off
    # (and could go negative); the sum is rebuilt from the buffer every window.
    fs = 1000.0
    rng = np.random.default_rng(5)
    loud = rng.normal(size=(200_000, 1)) * 1e3
    quiet = rng.normal(size=(5_000, 1)) * 1e-6
    x = np.vstack([loud, quiet])
    ma = moving_average(x, fs).values[-1, 0]
    r = sliding_rms(x, fs)[-1, 0]
    assert ma == pytest.approx(np.mean(np.abs(quiet[-100:])), rel=1e-9)
    assert r == pytest.approx(rms(quiet[-100:])[0], rel=1e-9)
    zeros = sliding_rms(np.vstack([loud, np.zeros((300, 1))]), fs)[-1, 0]
    assert zeros == 0.0


@njit
def _chain_like(x, step_n, ma_buf, ma_state, rms_buf, rms_state, out):
    n_frames = 0
    for i in range(x.shape[0]):
        out[i, 0] = moving_average_tick(step_n, ma_buf[0], ma_state[0], x[i])
        out[i, 1] = sliding_rms_tick(rms_buf[0], rms_state[0], x[i])
        if ma_state[0, MA_FRAME] > 0.5:
            n_frames += 1
    return n_frames


def test_tick_kernels_compose_inside_another_njit_function():
    fs = 1000.0
    x = _signal(800, 1)[:, 0]
    ma = MovingAverage(fs, 1)
    ma_buf, ma_state = moving_average_state(1, ma.window_n)
    rms_buf, rms_state = sliding_rms_state(1, ma.window_n)
    out = np.empty((len(x), 2))
    n_frames = _chain_like(x, ma.step_n, ma_buf, ma_state, rms_buf, rms_state, out)
    ref = moving_average(x, fs)
    np.testing.assert_array_equal(out[:, 0], ref.values)
    np.testing.assert_array_equal(out[:, 1], sliding_rms(x, fs))
    assert n_frames == len(ref.frame_index)
