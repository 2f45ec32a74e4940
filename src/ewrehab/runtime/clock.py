"""The loop clock: soft real time on Linux, or as fast as possible on the same code path.

Real time: a monotonic clock (``time.perf_counter``), ``time.sleep`` to ``spin_s`` before each
absolute deadline, then a busy-wait to the deadline. The period error of a tick is its start
minus its deadline (s); a tick that starts a full period late or more is an overrun and the
missed deadlines are skipped (no burst of catch-up ticks). Not real time: the clock is the
tick count times the period and nothing waits.

:func:`realtime_setup` tries ``SCHED_FIFO`` and CPU affinity and reports what it got;
:func:`frozen_gc` keeps the garbage collector out of the session.
"""

from __future__ import annotations

import contextlib
import gc
import os
import time

import numpy as np


class TickClock:
    """Deadlines every ``period_s``; ``errors_s`` keeps the period error of every tick (s,
    preallocated for ``max_ticks``), ``overruns`` counts overruns."""

    def __init__(self, period_s: float, realtime: bool, max_ticks: int, spin_s: float = 200e-6) -> None:
        self.period_s = period_s
        self.realtime = realtime
        self.spin_s = spin_s
        self.errors_s = np.zeros(max(1, max_ticks))
        self.n = 0
        self.overruns = 0
        self.late_s = 0.0
        self._k = 0
        self._t0 = time.perf_counter()

    def start(self) -> None:
        """Time zero is now; the first deadline is one period ahead."""
        self._t0 = time.perf_counter()
        self._k = 0
        self.n = 0
        self.overruns = 0

    def now(self) -> float:
        """Seconds since :meth:`start` (simulated ticks * period when not real time)."""
        if self.realtime:
            return time.perf_counter() - self._t0
        return self._k * self.period_s

    def wait(self) -> float:
        """Block until the next deadline; returns the tick's start time (s) and sets ``late_s``."""
        self._k += 1
        if not self.realtime:
            t = self._k * self.period_s
            self.late_s = 0.0
        else:
            p = self.period_s
            deadline = self._t0 + self._k * p
            pc = time.perf_counter
            rest = deadline - pc() - self.spin_s
            if rest > 0:
                time.sleep(rest)
            while pc() < deadline:
                pass
            t_abs = pc()
            self.late_s = t_abs - deadline
            if self.late_s >= p:
                self.overruns += 1
                self._k += int(self.late_s / p)  # skip the missed deadlines
            t = t_abs - self._t0
        if self.n < len(self.errors_s):
            self.errors_s[self.n] = self.late_s
            self.n += 1
        return t

    def stats(self) -> dict[str, float]:
        """Period error median, p99, p99.9 and max (µs), overruns and ticks."""
        return period_stats(self.errors_s[:self.n], self.overruns)


def period_stats(errors_s: np.ndarray, overruns: int) -> dict[str, float]:
    """Median, p99, p99.9 and max of |period error| (µs) of ``errors_s`` (s)."""
    e = np.abs(np.asarray(errors_s, dtype=np.float64)) * 1e6
    if len(e) == 0:
        return {"ticks": 0, "overruns": overruns, "median_us": float("nan"), "p99_us": float("nan"),
                "p999_us": float("nan"), "max_us": float("nan")}
    med, p99, p999 = np.percentile(e, [50, 99, 99.9])
    return {"ticks": int(len(e)), "overruns": int(overruns), "median_us": float(med), "p99_us": float(p99),
            "p999_us": float(p999), "max_us": float(e.max())}


def realtime_setup(fifo: bool, cpu: int, priority: int = 50) -> dict[str, str]:
    """Try SCHED_FIFO at ``priority`` (if ``fifo``) and pin to ``cpu`` (if >= 0) for the calling
    thread; returns what was obtained or why not (``{"sched": ..., "affinity": ...}``)."""
    out = {"sched": "SCHED_OTHER (not requested)", "affinity": "none (not requested)"}
    if cpu >= 0:
        try:
            os.sched_setaffinity(0, {cpu})
            out["affinity"] = f"cpu {cpu}"
        except (OSError, AttributeError, ValueError) as e:
            out["affinity"] = f"none ({type(e).__name__}: {e})"
    if fifo:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            out["sched"] = f"SCHED_FIFO {priority}"
        except (OSError, AttributeError) as e:
            out["sched"] = f"SCHED_OTHER (SCHED_FIFO not permitted: {e})"
    return out


def realtime_restore() -> None:
    """Back to SCHED_OTHER on every CPU."""
    with contextlib.suppress(OSError, AttributeError):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    with contextlib.suppress(OSError, AttributeError):
        os.sched_setaffinity(0, range(os.cpu_count() or 1))


@contextlib.contextmanager
def frozen_gc():
    """Collect once, freeze what exists and disable the collector for the block."""
    was = gc.isenabled()
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        yield
    finally:
        gc.unfreeze()
        if was:
            gc.enable()
