"""What session recording costs the tick, measured beside a baseline in the same run.

1. Producer cost per tick, as fast as it goes: fill a 40-column tick row, every 10 ticks copy a
   20 x 4 sEMG block (2 kHz), call ``poll``; with ``SessionWriter`` (its thread writing to disk)
   against the same copies into a plain preallocated numpy array (no recording).
2. A 1 kHz real-time loop (sleep to the absolute deadline, busy-wait the last 200 us) for
   ``--seconds``: period error median / p99 / p99.9 / max (us) and overruns (> 1 ms late),
   with the writer recording every tick against the same loop recording nothing.
3. The writer's drain rate: rows a second it wrote to the OS in part 1.

Usage: ``python bench/storage.py [--seconds N] [--ticks N]``. Timings only; nothing is asserted.
"""

from __future__ import annotations

import argparse
import gc
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from common import cpu_name, load_note  # noqa: E402

from ewrehab.storage.session_file import SessionWriter, StreamSpec  # noqa: E402

TICK = StreamSpec("tick", ("t_s", *(f"x{i}" for i in range(39))), 1000.0)
EMG = StreamSpec("emg", ("t_s", "emg_biceps_v", "emg_pronator_teres_v", "emg_supinator_v"), 2000.0)


class _Plain:
    """The baseline: the same copies into one preallocated array, nothing written."""

    def __init__(self, n: int) -> None:
        self.tick = np.zeros((n, 40))
        self.emg = np.zeros((2 * n, 4))
        self.k = 0
        self.j = 0

    def row(self) -> np.ndarray:
        self.k += 1
        return self.tick[self.k - 1]

    def push(self, block: np.ndarray) -> None:
        self.emg[self.j:self.j + len(block)] = block
        self.j += len(block)


def _producer(n: int, writer: SessionWriter | None, paced: bool) -> np.ndarray:
    """Run ``n`` ticks; return each tick's lateness (s) when ``paced``, else each tick's cost (s)."""
    values = np.random.default_rng(0).standard_normal(40)
    block = np.random.default_rng(1).standard_normal((20, 4))
    plain = _Plain(n) if writer is None else None
    tick = writer.stream("tick") if writer else None
    emg = writer.stream("emg") if writer else None
    out = np.empty(n)
    gc.collect()
    gc.freeze()
    gc.disable()
    t0 = time.perf_counter()
    for k in range(n):
        if paced:
            deadline = t0 + k * 1e-3
            while (now := time.perf_counter()) < deadline - 2e-4:
                time.sleep(deadline - 2e-4 - now)
            while (now := time.perf_counter()) < deadline:
                pass
            out[k] = now - deadline
        else:
            now = time.perf_counter()
        row = tick.next_row() if writer else plain.row()
        row[:] = values
        if k % 10 == 9:
            (emg if writer else plain).push(block)
        if writer:
            writer.poll(now)
        if not paced:
            out[k] = time.perf_counter() - now
    gc.enable()
    gc.unfreeze()
    return out


def _stats(x_s: np.ndarray) -> str:
    us = x_s * 1e6
    return (f"median {np.median(us):7.1f}  p99 {np.percentile(us, 99):7.1f}  p99.9 {np.percentile(us, 99.9):8.1f}  "
            f"max {us.max():8.1f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0, help="length of each real-time run, s")
    ap.add_argument("--ticks", type=int, default=100_000, help="ticks of the as-fast-as-possible run")
    a = ap.parse_args()
    print(f"{cpu_name()}; {load_note()}")
    with tempfile.TemporaryDirectory() as tmp:
        print(f"1. producer cost per tick ({a.ticks} ticks, 40-column row, sEMG 20x4 every 10 ticks), us:")
        print(f"   plain array (baseline)  {_stats(_producer(a.ticks, None, False))}")
        w = SessionWriter(Path(tmp) / "fast", [TICK, EMG], {})
        w.start()
        t0 = time.perf_counter()
        cost = _producer(a.ticks, w, False)
        w.close()
        wall = time.perf_counter() - t0
        print(f"   SessionWriter           {_stats(cost)}")
        rows = w.stream("tick").flushed_rows + w.stream("emg").flushed_rows
        print(f"   overflowed: {w.overflowed}; lost rows: {w.stream('tick').lost_rows + w.stream('emg').lost_rows}")
        print(f"3. writer drain rate: {rows / wall:,.0f} rows/s ({rows} rows in {wall:.2f} s, "
              f"{a.ticks / wall / 1e3:.1f}x real time)")
        n = int(a.seconds * 1000)
        print(f"2. 1 kHz real-time loop, {a.seconds:g} s each, period error (lateness) in us:")
        late = _producer(n, None, True)
        print(f"   recording nothing       {_stats(late)}  overruns {int(np.sum(late > 1e-3))}")
        w = SessionWriter(Path(tmp) / "rt", [TICK, EMG], {})
        w.start()
        late = _producer(n, w, True)
        w.close()
        print(f"   SessionWriter           {_stats(late)}  overruns {int(np.sum(late > 1e-3))}; "
              f"overflowed: {w.overflowed}")


if __name__ == "__main__":
    main()
