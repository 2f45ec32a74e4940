"""A preallocated ring of timestamped samples that a receiver thread fills and the control loop
drains: every sample comes out once, in order; an overflow is counted, never silent."""

from __future__ import annotations

import threading

import numpy as np


class SampleRing:
    """``push`` rows of ``n_channels`` values with their source time and loop time (s);
    ``drain`` returns copies of everything pushed since the last drain, oldest first.
    ``overflowed`` counts rows that were overwritten before being drained."""

    def __init__(self, n_channels: int, capacity: int = 65536) -> None:
        self.data = np.zeros((capacity, n_channels))
        self.t_source = np.zeros(capacity)
        self.t_loop = np.zeros(capacity)
        self.capacity = capacity
        self.pushed = 0
        self.drained = 0
        self.overflowed = 0
        self._lock = threading.Lock()

    def push(self, row: np.ndarray, t_source: float, t_loop: float) -> None:
        with self._lock:
            i = self.pushed % self.capacity
            self.data[i] = row
            self.t_source[i] = t_source
            self.t_loop[i] = t_loop
            self.pushed += 1
            if self.pushed - self.drained > self.capacity:
                self.overflowed += 1
                self.drained += 1

    def drain(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(data (n, n_channels), t_source (n,), t_loop (n,)) of the rows not yet drained."""
        with self._lock:
            idx = np.arange(self.drained, self.pushed) % self.capacity
            self.drained = self.pushed
            return self.data[idx], self.t_source[idx], self.t_loop[idx]
