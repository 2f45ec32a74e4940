"""Which mains frequency (50 or 60 Hz) a recording's sEMG picked up, for the notch's default."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import welch

MAINS_HZ = (50.0, 60.0)
MIN_PEAK_RATIO = 10.0  # a mains line stands this far (10 dB) above the sEMG spectrum around it


@dataclass(frozen=True)
class MainsEstimate:
    """``hz`` is 50.0, 60.0 or None (no clear line); ``ratio`` {Hz: line power / neighbouring band}."""

    hz: float | None
    ratio: dict[float, float]

    def describe(self) -> str:
        shown = ", ".join(f"{f:g} Hz {r:.1f}x" for f, r in self.ratio.items())
        if self.hz is None:
            return f"no mains line found in the sEMG (power over the neighbouring band: {shown})"
        return f"mains {self.hz:g} Hz detected in the sEMG (power over the neighbouring band: {shown})"


def detect_mains(emg_v: np.ndarray, fs_hz: float, max_s: float = 60.0) -> MainsEstimate:
    """Compare the Welch power (1 Hz bins) within ±1 Hz of 50 and 60 Hz with the median power of
    35-75 Hz away from both lines, summed over channels, in the first ``max_s`` s of (n, k) sEMG."""
    x = np.asarray(emg_v, dtype=np.float64)
    x = x.reshape(len(x), -1)[: int(max_s * fs_hz)]
    nper = int(min(len(x), round(fs_hz)))
    if nper < 16:
        return MainsEstimate(None, {f: float("nan") for f in MAINS_HZ})
    f, p = welch(x - x.mean(axis=0), fs=fs_hz, nperseg=nper, axis=0)
    p = p.sum(axis=1)
    band = (f >= 35) & (f <= 75) & (np.abs(f - 50) > 3) & (np.abs(f - 60) > 3)
    floor = float(np.median(p[band])) if band.any() else 0.0
    ratio = {}
    for hz in MAINS_HZ:
        line = np.abs(f - hz) <= 1.0
        ratio[hz] = float(p[line].max() / floor) if floor > 0 and line.any() else float("nan")
    best = max(MAINS_HZ, key=lambda h: ratio[h] if np.isfinite(ratio[h]) else -1.0)
    return MainsEstimate(best if ratio[best] >= MIN_PEAK_RATIO else None, ratio)
