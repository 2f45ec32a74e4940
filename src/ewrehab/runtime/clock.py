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
import math
import os
import time

from ..timing import TimingHistogram


class TickClock:
    """Deadlines every ``period_s``; ``errors`` keeps the statistics of every tick's period error
    (a :class:`TimingHistogram`, however long the session waits), ``overruns`` counts overruns."""

    def __init__(self, period_s: float, realtime: bool, spin_s: float = 200e-6) -> None:
        self.period_s = period_s
        self.realtime = realtime
        self.spin_s = spin_s
        self.errors = TimingHistogram()
        self.overruns = 0
        self.late_s = 0.0
        self._k = 0
        self._t0 = time.perf_counter()

    def start(self) -> None:
        """Time zero is now; the first deadline is one period ahead."""
        self._t0 = time.perf_counter()
        self._k = 0
        self.errors = TimingHistogram()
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
        self.errors.add(self.late_s)
        return t

    def stats(self) -> dict[str, float]:
        """Period error median, p99, p99.9 and max (µs), overruns and ticks."""
        h = self.errors
        med, p99, p999 = (1e6 * v for v in h.percentiles((50, 99, 99.9)))
        return {"ticks": int(h.n), "overruns": int(self.overruns), "median_us": med, "p99_us": p99,
                "p999_us": p999, "max_us": 1e6 * h.max_s if h.n else math.nan}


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
