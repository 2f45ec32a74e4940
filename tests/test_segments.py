"""Active-segment extraction: known synthetic bursts, rest, blips, streaming == batch, fit errors, real sEMG."""

from pathlib import Path

import numpy as np
import pytest
from numba import njit

from ewrehab.errors import UserInputError
from ewrehab.sensing.emg_filter import filter_emg
from ewrehab.sensing.envelope import moving_average
from ewrehab.sensing.segments import (
    S_DONE,
    S_DONE_END,
    S_DONE_START,
    ActiveSegmentDetector,
    extract_segments,
    segment_state,
    segment_tick,
)

RATES = [500.0, 1000.0, 1926.0, 2000.0]
DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"

# Onset/offset tolerance: the event is back-dated to the sample where the per-sample sliding
# mean crossed the threshold, which lags (onset) or leads (offset) the true edge by the
# fraction f of the 100 ms window needed to reach the threshold (f ~ 0.1 for a 4x burst), and
# rest noise can push the first confirming frame one 50 ms step later. One step plus 10 ms.
TOL_S = 0.060


def bursts_signal(fs, bursts, duration_s, amp=4.0, seed=0):
    """Filtered white noise (rest SD 1) whose SD is ``amp`` inside each (start_s, end_s) burst."""
    rng = np.random.default_rng(seed)
    n = int(round(duration_s * fs))
    gain = np.ones(n)
    for a, b in bursts:
        gain[int(round(a * fs)) : int(round(b * fs))] = amp
    return filter_emg(rng.normal(size=n) * gain, fs)


def random_bursts(rng, n=8, lead_s=2.0):
    t, out = lead_s, []
    for _ in range(n):
        d = rng.uniform(0.3, 1.5)
        out.append((t, t + d))
        t += d + rng.uniform(0.6, 1.5)
    return out, t + 1.0


def test_fit_sets_baseline_and_thresholds_from_rest_frames():
    fs = 1000.0
    rest = bursts_signal(fs, [], 3.0)
    det = ActiveSegmentDetector(fs, k_on=3.0, k_off=2.0).fit(rest)
    frames = moving_average(rest, fs).frame_values
    assert det.baseline_mean_ == pytest.approx(np.mean(frames))
    assert det.baseline_sd_ == pytest.approx(np.std(frames, ddof=1))
    assert det.on_threshold_ == pytest.approx(det.baseline_mean_ + 3.0 * det.baseline_sd_)
    assert det.off_threshold_ == pytest.approx(det.baseline_mean_ + 2.0 * det.baseline_sd_)


def test_fit_errors_are_user_input_errors():
    fs = 1000.0
    det = ActiveSegmentDetector(fs)
    with pytest.raises(UserInputError, match="too short"):
        det.fit(np.random.default_rng(0).normal(size=400))  # 7 frames, 8 needed
    with pytest.raises(UserInputError, match="zero SD"):
        det.fit(np.zeros(2000))
    with pytest.raises(UserInputError, match="NaN"):
        det.fit(np.full(2000, np.nan))
    with pytest.raises(UserInputError, match="fit"):
        det.step(0.0)
    with pytest.raises(UserInputError, match="one channel"):
        det.fit(np.zeros((2000, 2)))
    with pytest.raises(UserInputError):
        ActiveSegmentDetector(fs, k_on=1.0, k_off=2.0)
    with pytest.raises(UserInputError):
        ActiveSegmentDetector(fs, onset_frames=0)
    with pytest.raises(UserInputError):
        ActiveSegmentDetector(fs, min_duration_ms=-1.0)


@pytest.mark.parametrize("fs", RATES)
def test_synthetic_bursts_found_within_one_step(fs):
    rng = np.random.default_rng(int(fs))
    truth, dur = random_bursts(rng)
    x = bursts_signal(fs, truth, dur, seed=int(fs))
    segs = extract_segments(x, fs, rest=(0.1, 1.9))
    assert len(segs) == len(truth)
    on_err = np.array([s[0] - t[0] for s, t in zip(segs, truth)])
    off_err = np.array([s[1] - t[1] for s, t in zip(segs, truth)])
    assert np.all(np.abs(on_err) <= TOL_S)
    # an offset run is restarted (one more step late) whenever a rest frame exceeds the
    # 2.5-SD offset threshold (under 1 % of frames), so allow a few late offsets
    assert np.mean(np.abs(off_err) <= TOL_S) >= 0.85
    assert np.all(np.abs(off_err) <= 0.2)


@pytest.mark.parametrize("fs", [1000.0, 1926.0])
def test_rest_only_noise_gives_no_segments(fs):
    for seed in range(3):
        x = bursts_signal(fs, [], 60.0, seed=seed)
        assert extract_segments(x, fs, rest=(0.2, 3.0)) == []


def test_min_duration_drops_blips_and_active_never_flags_them():
    fs = 1000.0
    truth = [(2.0, 2.04), (3.0, 3.8), (4.5, 4.54)]  # 40 ms blips around a real burst
    x = bursts_signal(fs, truth, 6.0, amp=8.0, seed=3)
    # 150 ms leaves room for a blip's offset to be confirmed two steps late
    det = ActiveSegmentDetector(fs, min_duration_ms=150.0).fit(x[100:1900])
    active = det.process_block(x)
    segs = det.finish()
    assert len(segs) == 1
    assert segs[0][0] == pytest.approx(3.0, abs=TOL_S)
    assert segs[0][1] == pytest.approx(3.8, abs=TOL_S)
    t_active = np.flatnonzero(active) / fs
    assert t_active.min() > 3.0 and t_active.max() < 4.0
    # with a shorter minimum the blips are kept
    assert len(extract_segments(x, fs, rest=(0.1, 1.9), min_duration_ms=20.0)) == 3


def test_active_output_is_the_delayed_decision():
    fs = 1000.0
    rng = np.random.default_rng(7)
    truth, dur = random_bursts(rng)
    x = bursts_signal(fs, truth, dur, seed=7)
    det = ActiveSegmentDetector(fs).fit(x[100:1900])
    active = det.process_block(x)
    segs = det.finish()
    rises = np.flatnonzero(np.diff(active.astype(int)) == 1) + 1
    falls = np.flatnonzero(np.diff(active.astype(int)) == -1) + 1
    assert len(rises) == len(falls) == len(segs)
    w, s, min_n = det.window_n, det.step_n, det.min_n
    for (a, b), r, f in zip(segs, rises, falls):
        start, end = round(a * fs), round(b * fs)
        # on once the segment is certain to last min_duration: n >= start + min_n + W - 2
        assert start + min_n + w - 2 <= r <= start + min_n + w - 2 + s
        # off when the offset run is confirmed: within W + offset_frames * step of the end
        assert end < f <= end + w + det.offset_frames * s


def test_streaming_equals_batch_for_random_blocks():
    fs = 1926.0
    rng = np.random.default_rng(11)
    truth, dur = random_bursts(rng)
    x = bursts_signal(fs, truth, dur, amp=2.5, seed=11)
    rest = x[200:3600]
    batch = extract_segments(x, fs, rest=rest, merge_gap_ms=300.0)

    det = ActiveSegmentDetector(fs, merge_gap_ms=300.0).fit(rest)
    act_step = np.array([det.step(v) for v in x])
    assert det.finish() == batch

    det.reset()
    parts, i = [], 0
    while i < len(x):
        n = int(rng.integers(0, 700))
        parts.append(det.process_block(x[i : i + n]))
        i += n
    assert det.finish() == batch
    np.testing.assert_array_equal(np.concatenate(parts), act_step)
    assert len(batch) >= 5


def test_merge_gap_joins_close_segments():
    fs = 1000.0
    truth = [(2.0, 3.0), (3.3, 4.0)]
    x = bursts_signal(fs, truth, 5.0, amp=6.0, seed=5)
    apart = extract_segments(x, fs, rest=(0.1, 1.9))
    joined = extract_segments(x, fs, rest=(0.1, 1.9), merge_gap_ms=400.0)
    assert len(apart) == 2 and len(joined) == 1
    assert joined[0] == (apart[0][0], apart[1][1])


def test_segment_open_at_end_is_closed_by_finish():
    fs = 1000.0
    x = bursts_signal(fs, [(2.0, 3.0)], 3.0, amp=6.0, seed=6)
    segs = extract_segments(x, fs, rest=(0.1, 1.9))
    assert len(segs) == 1
    assert segs[0][0] == pytest.approx(2.0, abs=TOL_S)
    assert segs[0][1] == pytest.approx(3.0)


def test_rest_interval_equals_rest_samples_and_is_checked():
    fs = 1000.0
    x = bursts_signal(fs, [(2.0, 2.5)], 4.0, seed=8)
    assert extract_segments(x, fs, rest=(0.1, 1.9)) == extract_segments(x, fs, rest=x[100:1900])
    with pytest.raises(UserInputError, match="outside"):
        extract_segments(x, fs, rest=(3.0, 5.0))


def test_reset_keeps_fit_and_restarts_time():
    fs = 1000.0
    x = bursts_signal(fs, [(2.0, 2.5)], 4.0, amp=6.0, seed=9)
    det = ActiveSegmentDetector(fs).fit(x[100:1900])
    det.process_block(x)
    first = det.finish()
    det.process_block(x)
    assert det.finish() == first


@njit
def _chain_like(params, ma_buf, ma_state, state, x, active, ends):
    k = 0
    for i in range(x.shape[0]):
        active[i] = segment_tick(params, ma_buf, ma_state, state, x[i]) > 0.5
        if state[S_DONE] > 0.5:
            ends[k, 0] = state[S_DONE_START]
            ends[k, 1] = state[S_DONE_END]
            k += 1
    return k


def test_segment_tick_composes_inside_another_njit_function():
    fs = 1000.0
    rng = np.random.default_rng(12)
    truth, dur = random_bursts(rng, n=4)
    x = bursts_signal(fs, truth, dur, seed=12)
    det = ActiveSegmentDetector(fs).fit(x[100:1900])
    ma_buf, ma_state, state = segment_state(det.window_n)
    active = np.zeros(len(x), dtype=np.bool_)
    ends = np.zeros((len(x), 2))
    k = _chain_like(det.params_, ma_buf, ma_state, state, x, active, ends)
    np.testing.assert_array_equal(active, det.process_block(x))
    assert [(a / fs, b / fs) for a, b in ends[:k]] == det.segments
    assert k == len(truth)


needs_data = pytest.mark.skipif(not DATA.is_dir(), reason="shared real sEMG data not present")


@needs_data
def test_uci_knee_extension_segments_lead_the_movement():
    """5Nsen rectus femoris: one segment per knee extension, starting before the knee moves."""
    u = np.loadtxt(DATA / "uci_lower_limb" / "5Nsen.txt", skiprows=7)
    fs = 1000.0
    segs = extract_segments(filter_emg(u[:, 0], fs), fs, rest=(12.0, 13.4))
    angle = u[:, 4]
    moving = (angle < np.median(angle[:500]) - 20.0).astype(int)  # knee extended by > 20 deg
    m_on = np.flatnonzero(np.diff(moving) == 1) / fs
    m_off = np.flatnonzero(np.diff(moving) == -1) / fs
    assert len(m_on) == len(segs) == 4
    for (a, b), mon, moff in zip(segs, m_on, m_off):
        assert 0.0 < mon - a < 0.6  # electromechanical lead of EMG over motion
        assert b > moff


@needs_data
def test_kineticstoolkit_biceps_at_1926_hz():
    """Biceps bursts span 0.1-2.65 s, the last 0.7 s is rest."""
    k = np.loadtxt(DATA / "kineticstoolkit" / "emg_biceps_brachii.csv", delimiter=",", skiprows=1)
    fs = (len(k) - 1) / (k[-1, 0] - k[0, 0])
    x = filter_emg(k[:, 1] - np.median(k[:, 1]), fs)
    segs = extract_segments(x, fs, rest=(2.72, 3.22))
    assert len(segs) >= 1
    assert 0.05 < segs[0][0] < 0.15
    assert 2.5 < segs[-1][1] < 2.7


def test_offset_relative_to_peak_ends_segments_over_a_tonic_floor():
    """Between repeated bursts the muscle keeps a tonic level between the rest offset and onset
    thresholds; the peak-relative offset (a second offset threshold) still separates the bursts."""
    fs = 1000.0
    rng = np.random.default_rng(7)
    rest = rng.normal(0, 3e-6, 3000)
    amp = np.full(6000, 5.25e-6)  # tonic floor: ~6 frame SDs from either threshold below
    for k in range(4):
        amp[300 + 1500 * k: 1000 + 1500 * k] = 300e-6
    x = np.concatenate([rest, rng.normal(0, 1.0, 6000) * amp])
    plain = extract_segments(x, fs, rest=(0.0, 2.9), k_on=20.0)
    rel = extract_segments(x, fs, rest=(0.0, 2.9), k_on=20.0, off_peak_fraction=0.1)
    assert len(plain) == 1
    assert len(rel) == 4
    for k, (a, b) in enumerate(rel):
        assert abs(a - (3.3 + 1.5 * k)) < 0.06 and abs(b - (4.0 + 1.5 * k)) < 0.08
    with pytest.raises(UserInputError):
        ActiveSegmentDetector(fs, off_peak_fraction=1.0)
