"""Active-segment extraction: single-channel multi-threshold, delayed-decision (paper section 2.2).

The filtered sEMG of one channel goes through the rectified moving average of Eqs 14-15
(:func:`~ewrehab.sensing.envelope.moving_average_tick`); decisions are taken on its frames
(every ``step_ms``). Thresholds come from a rest recording (mean + k*SD of its frames): a
higher onset threshold and a lower offset threshold (hysteresis). An onset needs
``onset_frames`` consecutive frames at or above the onset threshold, an offset
``offset_frames`` consecutive frames below the offset threshold; each event is back-dated to
the first frame of its confirming run (onset: that frame's newest sample; offset: that frame's
oldest sample). A segment shorter than ``min_duration_ms`` is dropped, and the per-sample
``active`` output only turns on once the segment is certain to last that long, so it never
flags a dropped blip. Optionally, segments separated by at most ``merge_gap_ms`` are merged.
See docs/segments.md for the exact rules and the decision delay.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ..arrays import as_float, vector
from ..errors import UserInputError
from .envelope import (
    MA_FRAME,
    MovingAverage,
    moving_average_state,
    moving_average_tick,
    ms_to_samples,
)

# Layout of the detector's parameter vector (float64).
P_STEP = 0  # frame step, samples
P_WINDOW = 1  # moving-average window, samples
P_ON_THR = 2  # onset threshold, input unit
P_OFF_THR = 3  # offset threshold, input unit
P_ON_FRAMES = 4  # consecutive frames to confirm an onset
P_OFF_FRAMES = 5  # consecutive frames to confirm an offset
P_MIN_N = 6  # minimum segment duration, samples
P_GAP_N = 7  # merge gap, samples (0: never merge)
P_PEAK_FRAC = 8  # offset also when the mean falls below this fraction of the segment's peak (0: off)
SEG_PARAM_SIZE = 9

# Layout of the detector's state vector (float64; sample indices counted from reset).
S_N = 0  # index of the next sample
S_MODE = 1  # 0 rest, 1 inside a confirmed segment
S_ACTIVE = 2  # delayed per-sample output (1.0 active)
S_RUN = 3  # length of the current confirming run of frames
S_CAND = 4  # back-dated event index of the current run
S_START = 5  # start index of the current segment
S_PENDING = 6  # 1.0 if an ended segment waits for a possible merge
S_PEND_START = 7
S_PEND_END = 8
S_DONE = 9  # 1.0 if a segment was finalised at the sample just processed
S_DONE_START = 10
S_DONE_END = 11
S_LAST = 12  # last sample whose sliding mean was on the current side (rest: < on, segment: >= off)
S_PEAK = 13  # largest sliding mean since the current segment's onset was confirmed
SEG_STATE_SIZE = 14

MIN_REST_FRAMES = 8


def segment_state(window_n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rest state for :func:`segment_tick`: ma_buf (window_n,), ma_state (5,), state (13,)."""
    buf, ma = moving_average_state(1, window_n)
    state = np.zeros(SEG_STATE_SIZE)
    state[S_LAST] = -1.0
    return buf[0], ma[0], state


@njit(cache=True, nogil=True)
def _finalise(state: np.ndarray, start: float, end: float) -> None:
    state[S_DONE] = 1.0
    state[S_DONE_START] = start
    state[S_DONE_END] = end


@njit(cache=True, nogil=True)
def segment_tick(params: np.ndarray, ma_buf: np.ndarray, ma_state: np.ndarray, state: np.ndarray, x: float) -> float:
    """One filtered sEMG sample -> delayed active flag (1.0/0.0); mutates all state in place.

    ``ma_buf`` (window_n,) and ``ma_state`` (5,) are one moving-average channel row,
    ``state`` (13,) the detector state (from :func:`segment_state`), ``params`` (8,) laid out
    by ``P_*`` (``ActiveSegmentDetector.params_`` after ``fit``). When ``state[S_DONE]`` is 1.0
    after the call, a segment [S_DONE_START, S_DONE_END) (sample indices counted from the
    rest state, end exclusive) was finalised at this sample.
    """
    n = state[S_N]
    state[S_N] = n + 1.0
    state[S_DONE] = 0.0
    v = moving_average_tick(int(params[P_STEP]), ma_buf, ma_state, x)
    off_thr = params[P_OFF_THR]
    if state[S_MODE] > 0.5:
        if v > state[S_PEAK]:
            state[S_PEAK] = v
        rel = params[P_PEAK_FRAC] * state[S_PEAK]
        if rel > off_thr:
            off_thr = rel
    if state[S_MODE] < 0.5:
        if v < params[P_ON_THR]:
            state[S_LAST] = n
    elif v >= off_thr:
        state[S_LAST] = n
    if ma_state[MA_FRAME] < 0.5:
        return state[S_ACTIVE]
    w1 = params[P_WINDOW] - 1.0
    gap = params[P_GAP_N]
    if state[S_MODE] < 0.5:
        if v >= params[P_ON_THR]:
            if state[S_RUN] == 0.0:
                state[S_CAND] = state[S_LAST] + 1.0  # sample where the sliding mean crossed upwards
            state[S_RUN] += 1.0
            if state[S_RUN] >= params[P_ON_FRAMES]:
                state[S_MODE] = 1.0
                state[S_RUN] = 0.0
                state[S_LAST] = n
                state[S_PEAK] = v
                state[S_START] = state[S_CAND]
                if state[S_PENDING] > 0.5:
                    state[S_PENDING] = 0.0
                    if state[S_CAND] - state[S_PEND_END] <= gap:
                        state[S_START] = state[S_PEND_START]
                    else:
                        _finalise(state, state[S_PEND_START], state[S_PEND_END])
        else:
            state[S_RUN] = 0.0
        if state[S_MODE] < 0.5 and state[S_PENDING] > 0.5:
            earliest_start = state[S_CAND] if state[S_RUN] > 0.0 else n + 1.0
            if earliest_start - state[S_PEND_END] > gap:
                state[S_PENDING] = 0.0
                _finalise(state, state[S_PEND_START], state[S_PEND_END])
    else:
        if v < off_thr:
            if state[S_RUN] == 0.0:
                # oldest sample of the first window whose mean fell below the offset threshold
                state[S_CAND] = state[S_LAST] + 1.0 - w1
            state[S_RUN] += 1.0
            if state[S_RUN] >= params[P_OFF_FRAMES]:
                start = state[S_START]
                end = state[S_CAND]
                state[S_MODE] = 0.0
                state[S_RUN] = 0.0
                state[S_LAST] = n
                state[S_ACTIVE] = 0.0
                if end - start >= params[P_MIN_N]:
                    if gap > 0.0:
                        state[S_PENDING] = 1.0
                        state[S_PEND_START] = start
                        state[S_PEND_END] = end
                    else:
                        _finalise(state, start, end)
        else:
            state[S_RUN] = 0.0
    if state[S_MODE] > 0.5 and state[S_ACTIVE] < 0.5:
        # publish once the segment cannot end up shorter than the minimum duration
        earliest_end = state[S_CAND] if state[S_RUN] > 0.0 else n + 1.0 - w1
        if earliest_end - state[S_START] >= params[P_MIN_N]:
            state[S_ACTIVE] = 1.0
    return state[S_ACTIVE]


@njit(cache=True, nogil=True)
def segment_block(
    params: np.ndarray,
    ma_buf: np.ndarray,
    ma_state: np.ndarray,
    state: np.ndarray,
    x: np.ndarray,
    active: np.ndarray,
    seg_start: np.ndarray,
    seg_end: np.ndarray,
) -> int:
    """Run :func:`segment_tick` over x (n,); write ``active`` (n,) and finalised segments; return their count."""
    k = 0
    for i in range(x.shape[0]):
        active[i] = segment_tick(params, ma_buf, ma_state, state, x[i]) > 0.5
        if state[S_DONE] > 0.5:
            seg_start[k] = state[S_DONE_START]
            seg_end[k] = state[S_DONE_END]
            k += 1
    return k


def _as_channel(x: np.ndarray) -> np.ndarray:
    arr = as_float(x, "sEMG")
    if arr.ndim > 2 or (arr.ndim == 2 and arr.shape[1] != 1):
        raise UserInputError(f"active-segment extraction takes one channel, got an array of shape {arr.shape}")
    return np.ascontiguousarray(arr.reshape(-1))


class ActiveSegmentDetector:
    """Delayed-decision active-segment detector for one filtered sEMG channel (input unit, s).

    ``fit(rest)`` learns the thresholds from rest sEMG; ``step``/``process_block`` then stream
    samples, return the delayed per-sample active flag and append completed segments, as
    (start_s, end_s) with time 0 at the first sample after ``reset``, to :attr:`segments`.
    ``finish()`` closes a segment still open at the end of a recording.
    """

    def __init__(
        self,
        fs_hz: float,
        window_ms: float = 100.0,
        step_ms: float = 50.0,
        k_on: float = 4.0,
        k_off: float = 2.5,
        onset_frames: int = 2,
        offset_frames: int = 2,
        min_duration_ms: float = 100.0,
        merge_gap_ms: float = 0.0,
        off_peak_fraction: float = 0.0,
    ) -> None:
        self.fs_hz = fs_hz
        self.off_peak_fraction = off_peak_fraction
        self.window_ms = window_ms
        self.step_ms = step_ms
        self.k_on = k_on
        self.k_off = k_off
        self.onset_frames = onset_frames
        self.offset_frames = offset_frames
        self.min_duration_ms = min_duration_ms
        self.merge_gap_ms = merge_gap_ms
        self.window_n = ms_to_samples(window_ms, fs_hz, "window_ms")
        self.step_n = ms_to_samples(step_ms, fs_hz, "step_ms")
        if not k_on >= k_off:
            raise UserInputError(f"k_on ({k_on}) must be >= k_off ({k_off})")
        if int(onset_frames) != onset_frames or onset_frames < 1:
            raise UserInputError(f"onset_frames must be a positive integer, got {onset_frames}")
        if int(offset_frames) != offset_frames or offset_frames < 1:
            raise UserInputError(f"offset_frames must be a positive integer, got {offset_frames}")
        if not min_duration_ms >= 0 or not merge_gap_ms >= 0:
            raise UserInputError(
                f"min_duration_ms and merge_gap_ms must be >= 0, got {min_duration_ms} and {merge_gap_ms}"
            )
        self.min_n = max(1, int(np.floor(min_duration_ms * fs_hz / 1000.0 + 0.5)))
        self.gap_n = int(np.floor(merge_gap_ms * fs_hz / 1000.0 + 0.5))
        if not 0.0 <= off_peak_fraction < 1.0:
            raise UserInputError(f"off_peak_fraction must be in [0, 1), got {off_peak_fraction}")
        self.reset()

    def fit(self, rest_emg: np.ndarray) -> ActiveSegmentDetector:
        """Learn thresholds from filtered rest sEMG: mean and SD (ddof=1) of its Eq 15 frames."""
        rest = _as_channel(rest_emg)
        if not np.all(np.isfinite(rest)):
            raise UserInputError("rest sEMG contains NaN or infinite samples")
        frames = MovingAverage(self.fs_hz, 1, self.window_ms, self.step_ms).process_block(rest).frame_values[:, 0]
        if len(frames) < MIN_REST_FRAMES:
            need_s = (self.window_n + (MIN_REST_FRAMES - 1) * self.step_n) / self.fs_hz
            raise UserInputError(
                f"rest sEMG too short: {len(rest) / self.fs_hz:.3f} s gives {len(frames)} frames, need {need_s:.3f} s"
            )
        sd = float(np.std(frames, ddof=1))
        if not sd > 0:
            raise UserInputError("rest sEMG envelope has zero SD; cannot set thresholds (flat or clipped signal?)")
        self.baseline_mean_ = float(np.mean(frames))
        self.baseline_sd_ = sd
        self.on_threshold_ = self.baseline_mean_ + self.k_on * sd
        self.off_threshold_ = self.baseline_mean_ + self.k_off * sd
        self.params_ = np.array(
            [
                self.step_n,
                self.window_n,
                self.on_threshold_,
                self.off_threshold_,
                self.onset_frames,
                self.offset_frames,
                self.min_n,
                self.gap_n,
                self.off_peak_fraction,
            ],
            dtype=np.float64,
        )
        return self

    def reset(self) -> None:
        """Restart the stream (time 0 at the next sample) and forget collected segments; keeps the fit."""
        self.ma_buf, self.ma_state, self.state = segment_state(self.window_n)
        self.segments: list[tuple[float, float]] = []

    def _check_fitted(self) -> None:
        if not hasattr(self, "params_"):
            raise UserInputError("fit the active-segment detector on rest sEMG before streaming")

    def step(self, x: float) -> bool:
        """One filtered sample -> delayed active flag; a completed segment is appended to ``segments``."""
        self._check_fitted()
        a = segment_tick(self.params_, self.ma_buf, self.ma_state, self.state, float(vector(x, 1, "sEMG sample")[0]))
        if self.state[S_DONE] > 0.5:
            st = self.state
            self.segments.append((float(st[S_DONE_START] / self.fs_hz), float(st[S_DONE_END] / self.fs_hz)))
        return bool(a > 0.5)

    def process_block(self, x: np.ndarray) -> np.ndarray:
        """Block (n,) -> delayed active flags (n,) bool; completed segments are appended to ``segments``."""
        self._check_fitted()
        x1 = _as_channel(x)
        active = np.zeros(len(x1), dtype=np.bool_)
        s0 = np.empty(len(x1))
        s1 = np.empty(len(x1))
        k = segment_block(self.params_, self.ma_buf, self.ma_state, self.state, x1, active, s0, s1)
        self.segments.extend((float(a / self.fs_hz), float(b / self.fs_hz)) for a, b in zip(s0[:k], s1[:k]))
        return active

    def finish(self) -> list[tuple[float, float]]:
        """End of recording: close an open segment (at its pending offset, else the last sample),
        return all segments and reset the stream (the fit is kept)."""
        self._check_fitted()
        st = self.state
        segs = list(self.segments)
        if st[S_PENDING] > 0.5:
            segs.append((float(st[S_PEND_START] / self.fs_hz), float(st[S_PEND_END] / self.fs_hz)))
        if st[S_MODE] > 0.5:
            end = st[S_CAND] if st[S_RUN] > 0 else st[S_N]
            if end > st[S_START] and end - st[S_START] >= self.min_n:
                segs.append((float(st[S_START] / self.fs_hz), float(end / self.fs_hz)))
        self.reset()
        return segs


def extract_segments(
    x: np.ndarray, fs_hz: float, rest: np.ndarray | tuple[float, float], **params
) -> list[tuple[float, float]]:
    """Batch form: active segments (start_s, end_s) of a whole filtered single-channel recording.

    ``rest`` is either rest sEMG samples, or a ``(start_s, end_s)`` interval of ``x`` that is at
    rest. ``params`` are :class:`ActiveSegmentDetector` keywords.
    """
    x1 = _as_channel(x)
    if isinstance(rest, tuple) and len(rest) == 2:
        i0, i1 = (int(round(t * fs_hz)) for t in rest)
        if not 0 <= i0 < i1 <= len(x1):
            raise UserInputError(f"rest interval {rest} s is outside the {len(x1) / fs_hz:.3f} s recording")
        rest = x1[i0:i1]
    det = ActiveSegmentDetector(fs_hz, **params).fit(rest)
    det.process_block(x1)
    return det.finish()
