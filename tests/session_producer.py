"""A session producer for the kill -9 test (run as a script, killed by the test).

Writes a 1 kHz "tick" stream (one row a tick, filled in place) and a 2 kHz "emg" stream
(20-sample blocks every 10 ms) in real time; every value is a known function of the sample
index. Every 10 ticks it prints: monotonic time (s), rows produced, rows handed over and rows
flushed to the OS, for tick and emg.
"""
import sys
import time
from pathlib import Path

import numpy as np

from ewrehab.storage.session_file import SessionWriter, StreamSpec

TICK = StreamSpec("tick", ("t_s", "q_elbow_rad", "tau_elbow_nm", "k"), 1000.0)
EMG = StreamSpec("emg", ("t_s", "emg_biceps_v", "emg_triceps_v"), 2000.0)


def tick_values(k):
    """Tick columns for sample indices ``k`` (float64 scalar or array). Only correctly rounded
    arithmetic, so scalar and vector code give the same bits."""
    return [k * 1e-3, (k % 1000) * 1e-3 - 0.5, -0.25 * k, k * 1.0]


def emg_values(j):
    """sEMG columns for sample indices ``j`` (float64 scalar or array), in V."""
    return [j * 5e-4, 1e-4 * ((j * 7) % 13 - 6), 1e-6 * j]


def main(folder: Path) -> None:
    w = SessionWriter(folder, [TICK, EMG], {"session_id": "kill9"}, flush_s=0.05)
    w.start()
    tick, emg = w.stream("tick"), w.stream("emg")
    block = np.empty((20, 3))
    w.event(0.0, "state", "training")
    print("ready", flush=True)
    t0 = time.monotonic()
    k = 0
    while True:
        while (now := time.monotonic()) < t0 + k * 1e-3:
            time.sleep(max(0.0, t0 + k * 1e-3 - now - 2e-4))
        row = tick.next_row()
        for c, v in enumerate(tick_values(np.float64(k))):
            row[c] = v
        if k % 10 == 9:
            j = np.arange(2 * (k - 9), 2 * (k + 1), dtype=np.float64)
            for c, v in enumerate(emg_values(j)):
                block[:, c] = v
            emg.push(block)
        w.poll(now)
        if k % 10 == 9:
            print(f"{time.monotonic():.6f} {k + 1} {tick.handed_rows} {tick.flushed_rows} "
                  f"{2 * (k + 1)} {emg.handed_rows} {emg.flushed_rows}", flush=True)
        k += 1


if __name__ == "__main__":
    main(Path(sys.argv[1]))
