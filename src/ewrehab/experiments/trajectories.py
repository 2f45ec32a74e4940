"""Reference trajectories for the tracking experiments (Figs 10-11): pulse, triangular and
sinusoidal test signals and human-like minimum-jerk reaching sequences. Angles in rad, time in s.

Each function returns (q, qd, qdd), arrays of shape (n, 3) sampled at ``fs_hz`` around a rest
pose ``q0``. The "pulse" is a square wave whose edges are minimum-jerk transitions of
``edge_s`` (a true step has infinite velocity, which no controller or actuator can follow).
"""

from __future__ import annotations

import numpy as np

from ..control.reference import minimum_jerk as _mj
from ..errors import UserInputError


def reference_signal(kind: str, duration_s: float, fs_hz: float, q0: np.ndarray, amplitude: np.ndarray,
                period_s: float = 2.0, edge_s: float = 0.15) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pulse, triangular or sinusoidal reference of per-joint ``amplitude`` (rad) about ``q0``."""
    t = np.arange(int(round(duration_s * fs_hz))) / fs_hz
    amp = np.asarray(amplitude, dtype=np.float64)
    phase = (t % period_s) / period_s
    if kind == "sine":
        w = 2 * np.pi / period_s
        shape = np.sin(w * t)
        d1, d2 = w * np.cos(w * t), -w * w * np.sin(w * t)
    elif kind == "triangle":
        shape = 1 - 4 * np.abs(phase - 0.5)  # -1 .. 1; corners carry no acceleration feed-forward
        d1 = np.where(phase < 0.5, 4.0, -4.0) / period_s
        d2 = np.zeros_like(t)
    elif kind == "pulse":
        half = period_s / 2
        tau = t % half
        s, ds, dds = _mj(tau / edge_s)
        up = (t % period_s) < half
        shape = np.where(up, -1 + 2 * s, 1 - 2 * s)
        sign = np.where(up, 2.0, -2.0)
        d1 = sign * ds / edge_s
        d2 = sign * dds / edge_s**2
    else:
        raise UserInputError(f"unknown reference kind {kind!r}: use pulse, triangle or sine")
    q = q0 + shape[:, None] * amp
    return q, d1[:, None] * amp, d2[:, None] * amp


def minimum_jerk_sequence(duration_s: float, fs_hz: float, q0: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                          seed: int, move_s: tuple[float, float] = (0.8, 1.6),
                          pause_s: tuple[float, float] = (0.1, 0.5)) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Human-like point-to-point movements: random targets in [lo, hi] (rad) per joint,
    minimum-jerk profiles (Flash & Hogan 1985) of random duration, with pauses."""
    rng = np.random.default_rng(seed)
    n = int(round(duration_s * fs_hz))
    t = np.arange(n) / fs_hz
    q = np.empty((n, 3))
    qd = np.zeros((n, 3))
    qdd = np.zeros((n, 3))
    for j in range(3):
        t0, a = 0.0, q0[j]
        while t0 < duration_s:
            dur = rng.uniform(*move_s)
            b = rng.uniform(lo[j], hi[j])
            sel = (t >= t0) & (t < t0 + dur)
            s, ds, dds = _mj((t[sel] - t0) / dur)
            q[sel, j] = a + (b - a) * s
            qd[sel, j] = (b - a) * ds / dur
            qdd[sel, j] = (b - a) * dds / dur**2
            t1 = t0 + dur + rng.uniform(*pause_s)
            hold = (t >= t0 + dur) & (t < t1)
            q[hold, j] = b
            t0, a = t1, b
    return q, qd, qdd
