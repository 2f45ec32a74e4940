"""sEMG envelope: rectified moving average (Eqs 14-15) and RMS (Eq 16), paper section 2.2.

Reading of the printed equations (see docs/segments.md for the full note):

* Eq 14 averages "over H channels" inside a norm. The active-segment algorithm is stated to be
  single-channel, so we read Eq 14 per channel as full-wave rectification,
  ``|sEMG_raw(i)|``; channels are never mixed.
* Eq 15 as printed sums ``sEMG_aver(i + W_Trans)`` over j, which does not depend on j. The
  intended form is frames of ``W_Time`` samples taken every ``W_Trans`` samples:
  ``s(m) = (1/W_Time) * sum_{j = m*W_Trans}^{m*W_Trans + W_Time - 1} |x(j)|``.
* Eq 16 uses ``sqrt(sum x^2 / (N - 1))``; kept as printed.

Beyond the paper, an onset-oriented envelope for the force model (``kind="tkeo"``): the
causal Teager-Kaiser energy ``psi(n-1) = x(n-1)^2 - x(n-2) x(n)`` (one sample late; V^2),
which weighs the fast, high-frequency rise of a motor-unit burst, in place of ``x^2`` in the
same sliding window: ``sqrt(sum |psi| / (N - 1))``, in V.

Window and step are given in milliseconds and converted to whole samples at ``fs_hz`` (nearest
sample, at least one), so any sampling rate works. The streaming classes and batch functions
run the same numba per-sample kernels (:func:`moving_average_tick`, :func:`sliding_rms_tick`),
which the composed chain can also call. Values are in the input unit (volts in, volts out).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from ..arrays import as_float, block, vector
from ..errors import UserInputError

# Layout of a moving-average state row (float64, one row per channel).
MA_SUM = 0  # running sum of the rectified samples in the ring buffer
MA_POS = 1  # next write position in the ring buffer
MA_FILLED = 2  # samples in the buffer (saturates at the window length)
MA_TO_NEXT = 3  # samples left until the next frame completes
MA_FRAME = 4  # 1.0 if the sample just processed completed a frame (Eq 15), else 0.0
MA_STATE_SIZE = 5

# Layout of a sliding-RMS state row (float64, one row per channel).
RMS_SUM = 0  # running sum of squares in the ring buffer
RMS_POS = 1
RMS_FILLED = 2
RMS_STATE_SIZE = 3
RMS_X1 = 3  # previous input sample (TKEO only)
RMS_X2 = 4  # the one before it
ENVELOPE_STATE_SIZE = 5

ENVELOPES = ("rms", "tkeo")  # kinds of :func:`envelope_tick`, by code 0, 1


def ms_to_samples(ms: float, fs_hz: float, name: str) -> int:
    """Whole samples (nearest, at least 1) spanning ``ms`` milliseconds at ``fs_hz``."""
    if not fs_hz > 0:
        raise UserInputError(f"sampling rate must be positive, got {fs_hz} Hz")
    if not ms > 0:
        raise UserInputError(f"{name} must be positive, got {ms} ms")
    n = int(math.floor(ms * fs_hz / 1000.0 + 0.5))
    if n < 1:
        raise UserInputError(f"{name}={ms} ms is shorter than one sample at {fs_hz} Hz")
    return n


def moving_average_state(n_channels: int, window_n: int) -> tuple[np.ndarray, np.ndarray]:
    """Rest state for :func:`moving_average_tick`: ring buffers (channels, window_n), state (channels, 5)."""
    buf = np.zeros((n_channels, window_n))
    state = np.zeros((n_channels, MA_STATE_SIZE))
    state[:, MA_TO_NEXT] = window_n
    return buf, state


def sliding_rms_state(n_channels: int, window_n: int) -> tuple[np.ndarray, np.ndarray]:
    """Rest state for :func:`sliding_rms_tick` and :func:`envelope_tick`: ring buffers
    (channels, window_n), state (channels, 5)."""
    return np.zeros((n_channels, window_n)), np.zeros((n_channels, ENVELOPE_STATE_SIZE))


def envelope_code(kind: str) -> int:
    """Code of an envelope kind for :func:`envelope_tick`."""
    if kind not in ENVELOPES:
        raise UserInputError(f"envelope must be one of {', '.join(ENVELOPES)}, got {kind!r}")
    return ENVELOPES.index(kind)


@njit(cache=True, nogil=True)
def _ring_push(buf: np.ndarray, state: np.ndarray, v: float, i_sum: int, i_pos: int, i_filled: int) -> int:
    """Put ``v`` in the ring buffer, update the running sum; return the number of samples held.

    When the write position wraps, the sum is recomputed from the buffer (O(1) amortised), so
    round-off cannot accumulate over long runs; it is also clipped at zero.
    """
    w = buf.shape[0]
    pos = int(state[i_pos])
    filled = int(state[i_filled])
    s = state[i_sum]
    if filled == w:
        s -= buf[pos]
    else:
        filled += 1
    buf[pos] = v
    s += v
    pos += 1
    if pos == w:
        pos = 0
        s = 0.0
        for k in range(w):
            s += buf[k]
    if s < 0.0:
        s = 0.0
    state[i_sum] = s
    state[i_pos] = pos
    state[i_filled] = filled
    return filled


@njit(cache=True, nogil=True)
def moving_average_tick(step_n: int, buf: np.ndarray, state: np.ndarray, x: float) -> float:
    """Mean of ``|x|`` over the last ``buf.shape[0]`` samples (fewer before the window fills).

    ``buf`` (window_n,) and ``state`` (5,) are one channel's row, mutated in place. After the
    call ``state[MA_FRAME]`` is 1.0 when this sample completes an Eq 15 frame: the first at the
    window_n-th sample, then every ``step_n`` samples; the returned value is that frame's value.
    """
    filled = _ring_push(buf, state, abs(x), MA_SUM, MA_POS, MA_FILLED)
    to_next = state[MA_TO_NEXT] - 1.0
    if to_next <= 0.0:
        state[MA_FRAME] = 1.0
        to_next = step_n
    else:
        state[MA_FRAME] = 0.0
    state[MA_TO_NEXT] = to_next
    return state[MA_SUM] / filled


@njit(cache=True, nogil=True)
def moving_average_block(
    step_n: int, buf: np.ndarray, state: np.ndarray, x: np.ndarray, out: np.ndarray, frame: np.ndarray
) -> None:
    """Run :func:`moving_average_tick` over x (n, channels); ``frame[i]`` is True where a frame completed."""
    for i in range(x.shape[0]):
        for c in range(x.shape[1]):
            out[i, c] = moving_average_tick(step_n, buf[c], state[c], x[i, c])
        frame[i] = state[0, MA_FRAME] > 0.5


@njit(cache=True, nogil=True)
def sliding_rms_tick(buf: np.ndarray, state: np.ndarray, x: float) -> float:
    """Eq 16 RMS, ``sqrt(sum x^2 / (n - 1))``, over the last n = ``buf.shape[0]`` samples.

    Before the window fills, n is the number of samples seen; for n = 1 the denominator is 1.
    ``buf`` (window_n,) and ``state`` (3,) are one channel's row, mutated in place.
    """
    filled = _ring_push(buf, state, x * x, RMS_SUM, RMS_POS, RMS_FILLED)
    den = filled - 1 if filled > 1 else 1
    return math.sqrt(state[RMS_SUM] / den)


@njit(cache=True, nogil=True)
def envelope_tick(kind: int, buf: np.ndarray, state: np.ndarray, x: float) -> float:
    """The force model's envelope of one sample: Eq 16 RMS (``kind`` 0) or the square root of the
    sliding mean of the causal Teager-Kaiser energy ``|x(n-1)^2 - x(n-2) x(n)|`` (``kind`` 1), V."""
    if kind == 0:
        return sliding_rms_tick(buf, state, x)
    x1 = state[RMS_X1]
    psi = x1 * x1 - state[RMS_X2] * x
    state[RMS_X2] = x1
    state[RMS_X1] = x
    filled = _ring_push(buf, state, abs(psi), RMS_SUM, RMS_POS, RMS_FILLED)
    den = filled - 1 if filled > 1 else 1
    return math.sqrt(state[RMS_SUM] / den)


@njit(cache=True, nogil=True)
def sliding_rms_block(kind: int, buf: np.ndarray, state: np.ndarray, x: np.ndarray, out: np.ndarray) -> None:
    """Run :func:`envelope_tick` over x (n, channels)."""
    for i in range(x.shape[0]):
        for c in range(x.shape[1]):
            out[i, c] = envelope_tick(kind, buf[c], state[c], x[i, c])


def _batch(x: np.ndarray) -> np.ndarray:
    arr = as_float(x, "x")
    if arr.ndim not in (1, 2):
        raise UserInputError(f"x must have shape (n,) or (n, channels), got {arr.shape}")
    return arr


class MovingAverageBlock(NamedTuple):
    """Output of :meth:`MovingAverage.process_block` and :func:`moving_average`."""

    values: np.ndarray  # sliding mean of |x| at every sample, (n, channels)
    frame_index: np.ndarray  # sample index (counted from reset) at which each frame completed, (m,)
    frame_values: np.ndarray  # Eq 15 frame values, (m, channels)


class MovingAverage:
    """Streaming rectified moving average (Eqs 14-15) per channel, input unit in and out.

    Every sample gives the sliding mean of ``|x|`` over the last ``window_ms``; every
    ``step_ms`` (once the window is full) that value is also an Eq 15 frame. ``step`` sets
    :attr:`frame_ready`; ``process_block`` returns the frames with their sample indices.
    """

    def __init__(self, fs_hz: float, n_channels: int = 1, window_ms: float = 100.0, step_ms: float = 50.0) -> None:
        self.fs_hz = fs_hz
        self.n_channels = n_channels
        self.window_ms = window_ms
        self.step_ms = step_ms
        self.window_n = ms_to_samples(window_ms, fs_hz, "window_ms")
        self.step_n = ms_to_samples(step_ms, fs_hz, "step_ms")
        self.reset()

    def reset(self) -> None:
        """Empty the window; the sample count (frame indices) restarts at 0."""
        self.buf, self.state = moving_average_state(self.n_channels, self.window_n)
        self.n_seen = 0
        self.frame_ready = False

    def step(self, x: np.ndarray) -> np.ndarray:
        """One sample per channel (channels,) -> sliding mean (channels,); sets ``frame_ready``."""
        x1 = vector(x, self.n_channels, "x")
        out = np.empty(self.n_channels)
        for c in range(self.n_channels):
            out[c] = moving_average_tick(self.step_n, self.buf[c], self.state[c], float(x1[c]))
        self.frame_ready = bool(self.state[0, MA_FRAME] > 0.5)
        self.n_seen += 1
        return out

    def process_block(self, x: np.ndarray) -> MovingAverageBlock:
        """Block (n, channels) -> per-sample means and the frames completed in it; state carries over."""
        x2 = block(x, self.n_channels, "x")
        out = np.empty_like(x2)
        frame = np.zeros(len(x2), dtype=np.bool_)
        moving_average_block(self.step_n, self.buf, self.state, x2, out, frame)
        local = np.flatnonzero(frame)
        if len(x2):
            self.frame_ready = bool(frame[-1])
        start = self.n_seen
        self.n_seen += len(x2)
        return MovingAverageBlock(out, local + start, out[local])


class SlidingRms:
    """Streaming per-sample Eq 16 RMS over the last ``window_ms`` per channel, input unit in and
    out; ``kind="tkeo"`` gives the Teager-Kaiser envelope of :func:`envelope_tick` instead."""

    def __init__(self, fs_hz: float, n_channels: int = 1, window_ms: float = 100.0, kind: str = "rms") -> None:
        self.fs_hz = fs_hz
        self.n_channels = n_channels
        self.window_ms = window_ms
        self.kind = kind
        self.code = envelope_code(kind)
        self.window_n = ms_to_samples(window_ms, fs_hz, "window_ms")
        self.reset()

    def reset(self) -> None:
        """Empty the window."""
        self.buf, self.state = sliding_rms_state(self.n_channels, self.window_n)

    def step(self, x: np.ndarray) -> np.ndarray:
        """One sample per channel (channels,) -> RMS (channels,)."""
        x1 = vector(x, self.n_channels, "x")
        out = np.empty(self.n_channels)
        for c in range(self.n_channels):
            out[c] = envelope_tick(self.code, self.buf[c], self.state[c], float(x1[c]))
        return out

    def process_block(self, x: np.ndarray) -> np.ndarray:
        """Block (n, channels) -> RMS (n, channels); state carries over to the next call."""
        x2 = block(x, self.n_channels, "x")
        out = np.empty_like(x2)
        sliding_rms_block(self.code, self.buf, self.state, x2, out)
        return out


def moving_average(
    x: np.ndarray, fs_hz: float, window_ms: float = 100.0, step_ms: float = 50.0
) -> MovingAverageBlock:
    """Batch form of :class:`MovingAverage` on a whole (n,) or (n, channels) recording.

    ``values`` has the shape of ``x``; ``frame_values`` is (m,) for 1-D input, else (m, channels).
    """
    arr = _batch(x)
    two_d = arr.reshape(len(arr), -1)
    res = MovingAverage(fs_hz, two_d.shape[1], window_ms, step_ms).process_block(two_d)
    if arr.ndim == 1:
        return MovingAverageBlock(res.values[:, 0], res.frame_index, res.frame_values[:, 0])
    return res


def sliding_rms(x: np.ndarray, fs_hz: float, window_ms: float = 100.0, kind: str = "rms") -> np.ndarray:
    """Batch form of :class:`SlidingRms` on a whole (n,) or (n, channels) recording."""
    arr = _batch(x)
    two_d = arr.reshape(len(arr), -1)
    return SlidingRms(fs_hz, two_d.shape[1], window_ms, kind).process_block(two_d).reshape(arr.shape)


def rms(x: np.ndarray) -> np.ndarray | float:
    """Eq 16 RMS of a whole segment along axis 0: ``sqrt(sum x^2 / (N - 1))``, N >= 2."""
    arr = as_float(x, "x")
    if arr.ndim == 0 or arr.shape[0] < 2:
        raise UserInputError(f"RMS (Eq 16) needs at least 2 samples, got shape {arr.shape}")
    out = np.sqrt(np.sum(arr * arr, axis=0) / (arr.shape[0] - 1))
    return float(out) if out.ndim == 0 else out
