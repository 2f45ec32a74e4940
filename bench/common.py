"""Helpers shared by the benchmark scripts: the machine they ran on and a best-of timer."""

from __future__ import annotations

import gc
import math
import os
import platform
import time


def cpu_name() -> str:
    """The CPU model, from /proc/cpuinfo where there is one."""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def load_note() -> str:
    """The 1, 5 and 15 min load averages: other work on the 2 cores inflates timings."""
    try:
        la = os.getloadavg()
    except OSError:
        return "load average n/a"
    return f"load average {la[0]:.2f} {la[1]:.2f} {la[2]:.2f}"


def best_of(fn, repeats: int) -> float:
    """Best wall time (s) of ``repeats`` calls."""
    best = math.inf
    for _ in range(repeats):
        gc.collect()
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best
