"""Motion-intention detection on a force signal: threshold, hysteresis, minimum duration, sign.

The subject intends to move when the (fused) force exceeds ``threshold`` (2 N by default, in
the force signal's own units) and stops intending when it falls back below
``threshold - hysteresis``. A crossing must persist ``min_duration_ms`` before it is confirmed;
the event is then back-dated to the interpolated crossing instant, so event times are exact to
a fraction of a sample while the *decision* is delayed by at most ``min_duration_ms``.
With ``bidirectional`` the detector also starts on ``force < -threshold`` (direction -1).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from ..arrays import as_float
from ..errors import UserInputError

# state layout: [active_dir, cand_dir, cand_count, cand_cross_idx, prev_value, sample_idx]
_ACTIVE, _CAND_DIR, _CAND_N, _CAND_X, _PREV, _IDX = range(6)


@njit(cache=True, nogil=True)
def _crossing(prev: float, v: float, level: float, idx: float) -> float:
    """Fractional sample index where the line prev -> v crosses ``level``."""
    if not np.isfinite(prev) or v == prev:
        return idx
    frac = (level - prev) / (v - prev)
    if frac < 0.0:
        frac = 0.0
    elif frac > 1.0:
        frac = 1.0
    return idx - 1.0 + frac


@njit(cache=True, nogil=True)
def intention_tick(state: np.ndarray, params: np.ndarray, v: float, ev: np.ndarray) -> int:
    """One sample. params = [thr_on, thr_off, min_samples, bidirectional].

    Returns the confirmed intent (-1, 0, +1). ``ev`` = [code, direction, crossing index] is
    written in place: code +1 start, -1 stop, 0 none.
    """
    thr_on, thr_off, min_n, bidir = params[0], params[1], params[2], params[3]
    idx = state[_IDX]
    prev = state[_PREV]
    active = state[_ACTIVE]
    ev[0] = 0.0
    if active == 0.0:
        d = 0.0
        if v > thr_on:
            d = 1.0
        elif bidir > 0.0 and v < -thr_on:
            d = -1.0
        if d != 0.0:
            if state[_CAND_DIR] != d:
                state[_CAND_DIR] = d
                state[_CAND_N] = 0.0
                state[_CAND_X] = _crossing(prev, v, d * thr_on, idx)
            state[_CAND_N] += 1.0
            if state[_CAND_N] >= min_n:
                state[_ACTIVE] = d
                ev[0], ev[1], ev[2] = 1.0, d, state[_CAND_X]
                state[_CAND_DIR] = 0.0
                state[_CAND_N] = 0.0
        else:
            state[_CAND_DIR] = 0.0
            state[_CAND_N] = 0.0
    else:
        if active * v < thr_off:
            if state[_CAND_N] == 0.0:
                state[_CAND_X] = _crossing(prev, v, active * thr_off, idx)
            state[_CAND_N] += 1.0
            if state[_CAND_N] >= min_n:
                ev[0], ev[1], ev[2] = -1.0, active, state[_CAND_X]
                state[_ACTIVE] = 0.0
                state[_CAND_N] = 0.0
        else:
            state[_CAND_N] = 0.0
    state[_PREV] = v
    state[_IDX] = idx + 1.0
    return int(state[_ACTIVE])


@njit(cache=True, nogil=True)
def intention_block(state: np.ndarray, params: np.ndarray, x: np.ndarray,
                    intent: np.ndarray, events: np.ndarray) -> int:
    """Run a (n,) block; fills ``intent`` (n,) and ``events`` rows [code, dir, idx]; returns #events."""
    ev = np.zeros(3)
    n_ev = 0
    for i in range(x.shape[0]):
        intent[i] = intention_tick(state, params, x[i], ev)
        if ev[0] != 0.0:
            events[n_ev, 0], events[n_ev, 1], events[n_ev, 2] = ev[0], ev[1], ev[2]
            n_ev += 1
    return n_ev


@dataclass(frozen=True)
class IntentEvent:
    """A confirmed start or stop of intended motion; ``time_s`` is the interpolated crossing."""

    kind: str  # "start" or "stop"
    direction: int  # +1 or -1
    time_s: float


class IntentionDetector:
    """Streaming threshold detector on one force channel (units of the input, N by default)."""

    def __init__(self, fs_hz: float, threshold: float = 2.0, hysteresis: float = 0.0,
                 min_duration_ms: float = 0.0, bidirectional: bool = False) -> None:
        if threshold <= 0:
            raise UserInputError(f"intention threshold must be positive, got {threshold}")
        if not 0 <= hysteresis < threshold:
            raise UserInputError(f"hysteresis must be in [0, threshold), got {hysteresis}")
        if min_duration_ms < 0:
            raise UserInputError(f"minimum duration must be >= 0 ms, got {min_duration_ms}")
        self.fs_hz = fs_hz
        self.threshold = threshold
        self.hysteresis = hysteresis
        self.min_duration_ms = min_duration_ms
        self.bidirectional = bidirectional
        min_n = max(1.0, round(min_duration_ms * 1e-3 * fs_hz))
        self.params = np.array([threshold, threshold - hysteresis, min_n, 1.0 if bidirectional else 0.0])
        self.reset()

    def reset(self) -> None:
        """Forget everything: no intent, sample counter at 0."""
        self.state = np.zeros(6)
        self.state[_PREV] = np.nan
        self.events: list[IntentEvent] = []
        self._x1, self._intent1, self._rows1 = np.empty(1), np.empty(1, dtype=np.int64), np.empty((1, 3))

    def _collect(self, rows: np.ndarray) -> list[IntentEvent]:
        new = [IntentEvent("start" if r[0] > 0 else "stop", int(r[1]), float(r[2]) / self.fs_hz) for r in rows]
        self.events.extend(new)
        return new

    def step(self, v: float) -> int:
        """One sample; returns the confirmed intent (-1, 0, +1). Events go to ``events``."""
        try:  # the buffers are reused: no allocation per sample
            self._x1[0] = v
        except (TypeError, ValueError):
            raise UserInputError(f"a force sample is one number, got shape {np.shape(v)}") from None
        if intention_block(self.state, self.params, self._x1, self._intent1, self._rows1):
            self._collect(self._rows1)
        return int(self._intent1[0])

    def process_block(self, x: np.ndarray) -> np.ndarray:
        """A (n,) block; returns the intent per sample and appends events."""
        xx = as_float(x, "force")
        if xx.ndim > 2 or (xx.ndim == 2 and xx.shape[1] != 1):
            raise UserInputError(f"the intention detector takes one force channel, shape (n,), got {xx.shape}")
        xx = np.ascontiguousarray(xx.reshape(-1))
        intent = np.empty(xx.size, dtype=np.int64)
        rows = np.empty((xx.size, 3))
        n = intention_block(self.state, self.params, xx, intent, rows)
        self._collect(rows[:n])
        return intent


def detect_intention(x: np.ndarray, fs_hz: float, **kwargs) -> tuple[np.ndarray, list[IntentEvent]]:
    """Batch form: intent per sample and the events of a whole (n,) series."""
    det = IntentionDetector(fs_hz, **kwargs)
    intent = det.process_block(x)
    return intent, det.events
