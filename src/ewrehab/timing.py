"""Running statistics of durations in fixed memory, for any number of samples: the loop's period
errors and compute times (runtime) and the intervals between the SYNCs a CANopen master sends
(hardware)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


class TimingHistogram:
    """Running statistics of a duration (s) over any number of ticks in fixed memory: exact count
    and max, percentiles from log-spaced bins 1 % wide from 10 ns to 100 s (a percentile is its
    bin's upper edge, so at most 1 % high; below 10 ns counts as 10 ns)."""

    LO_S, HI_S, BINS = 1e-8, 1e2, 2316  # (HI/LO) ** (1/BINS) = 1.01

    def __init__(self) -> None:
        self.counts = np.zeros(self.BINS + 1, dtype=np.int64)
        self._inv = self.BINS / math.log(self.HI_S / self.LO_S)
        self.n = 0
        self.max_s = 0.0

    def add(self, x_s: float) -> None:
        """One value (s; its magnitude is kept)."""
        a = abs(x_s)
        i = int(math.log(a / self.LO_S) * self._inv) + 1 if a > self.LO_S else 0
        self.counts[min(i, self.BINS)] += 1
        self.n += 1
        if a > self.max_s:
            self.max_s = a

    def percentiles(self, qs: Sequence[float]) -> list[float]:
        """The ``qs`` (0-100) percentiles (s); nan when empty."""
        if self.n == 0:
            return [math.nan for _ in qs]
        cum = np.cumsum(self.counts)
        out = []
        for q in qs:
            i = int(np.searchsorted(cum, max(1.0, math.ceil(q / 100.0 * self.n))))
            out.append(min(self.LO_S * math.exp(i / self._inv), self.max_s))
        return out


__all__ = ["TimingHistogram"]
