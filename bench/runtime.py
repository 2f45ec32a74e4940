"""Real-time runtime benchmark: a real-time session on the sim backend with the terminal view on,
beside four empty loops measured in the same run.

1. ``ewrehab run --mode active --joint elbow --duration D`` in a pseudo-terminal (so the live view
   renders, at ~10 Hz, as for a user), SCHED_FIFO when permitted, pinned to the empty loops' CPU; from its recording: period
   error median / p99 / p99.9 / max (µs), overruns, the per-tick compute of the pipeline (read
   -> supervisor -> loop -> command, without the sim's physics step) and the whole tick with it,
   and the session process's CPU use.
2. Empty loops doing no work on the same clock code (:class:`ewrehab.runtime.clock.TickClock`),
   each in its own process for ``--empty-s`` s: plain ``time.sleep`` to each deadline, and sleep
   plus a final 200 µs busy-wait, each without and with SCHED_FIFO + CPU affinity.
3. Which targets were met: p99 period error <= 50 µs; p99.9 and overruns within 1.5x of the
   empty sleep+spin loop (with the session's scheduling); compute <= 10 % of the period at p99.

Usage: python bench/runtime.py [--duration 60] [--empty-s 15] [--rate 1000]
"""

from __future__ import annotations

import argparse
import json
import os
import pty
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import cpu_name, load_note  # noqa: E402

LOOP_CPU = (os.cpu_count() or 1) - 1  # the CPU of the loops with affinity (the session too)


def empty_loop(kind: str, fifo: bool, seconds: float, rate_hz: float) -> dict:
    """One empty loop (run in a child process); returns its period statistics and scheduling."""
    from ewrehab.runtime.clock import TickClock, frozen_gc, realtime_setup

    period = 1.0 / rate_hz
    n = int(seconds * rate_hz)
    rt = realtime_setup(True, LOOP_CPU) if fifo else {"sched": "SCHED_OTHER", "affinity": "none"}
    clock = TickClock(period, True, spin_s=200e-6 if kind == "spin" else 0.0)
    with frozen_gc():
        clock.start()
        for _ in range(n):
            clock.wait()
    return {**clock.stats(), **rt}


def run_session(duration: float, rate_hz: float) -> dict:
    """``ewrehab run`` in a pseudo-terminal; the figures from its recording and rusage."""
    from ewrehab.storage.session_file import read_session

    from ewrehab.runtime.config import default_toml

    exe = str(Path(sys.executable).with_name("ewrehab"))
    with tempfile.TemporaryDirectory() as data:
        cfg = Path(data) / "bench.toml"  # the same CPU as the empty loops with affinity
        cfg.write_text(default_toml().replace("cpu = -1", f"cpu = {LOOP_CPU}", 1))
        master, slave = pty.openpty()
        t0 = time.perf_counter()
        p = subprocess.Popen([exe, "run", "--config", str(cfg), "--mode", "active", "--joint", "elbow",
                              "--duration", str(duration), "--rate", str(rate_hz), "--data-dir", data],
                             stdin=slave, stdout=slave, stderr=slave, close_fds=True)
        os.close(slave)
        screen = bytearray()

        def drain() -> None:
            while True:
                try:
                    chunk = os.read(master, 65536)
                except OSError:
                    return
                if not chunk:
                    return
                screen.extend(chunk)
        th = threading.Thread(target=drain, daemon=True)
        th.start()
        _, status, ru = os.wait4(p.pid, 0)
        wall = time.perf_counter() - t0
        th.join(2.0)
        os.close(master)
        folder = next((Path(data) / "sessions").iterdir())
        d = read_session(folder)
    end = d.meta["end"]
    tk = d.streams["tick"]
    train = tk["state"] == 3
    if not train.any():  # ended before training (a fault while calibrating): every tick
        train = np.ones(len(tk["t_s"]), dtype=bool)
    comp, whole = tk["compute_us"][train], tk["tick_us"][train]
    text = screen.decode("utf-8", "replace")
    return {"exit": os.waitstatus_to_exitcode(status), "end_state": end["end_state"], "reason": end["reason"],
            "timing": end["timing"], "realtime": end["realtime"], "view_frames": text.count("ewrehab session"),
            "compute_us": np.percentile(comp, [50, 99, 99.9]).tolist() + [float(comp.max())],
            "tick_us": np.percentile(whole, [50, 99, 99.9]).tolist() + [float(whole.max())],
            "cpu_s": ru.ru_utime + ru.ru_stime, "wall_s": wall, "ticks_recorded": int(len(tk["t_s"]))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0, help="training time of the session, s")
    ap.add_argument("--empty-s", type=float, default=15.0, help="length of each empty loop, s")
    ap.add_argument("--rate", type=float, default=1000.0, help="loop rate, Hz")
    ap.add_argument("--empty-loop", nargs=2, metavar=("KIND", "FIFO"), help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.empty_loop:
        print(json.dumps(empty_loop(a.empty_loop[0], a.empty_loop[1] == "1", a.empty_s, a.rate)))
        return
    print(f"# runtime benchmark: {cpu_name()}, {os.cpu_count()} CPUs, {load_note()}")
    print(f"# session: ewrehab run --mode active --joint elbow --duration {a.duration:g} at {a.rate:g} Hz, "
          f"live view on (pseudo-terminal)")
    s = run_session(a.duration, a.rate)
    loops = {}
    for kind in ("sleep", "spin"):
        for fifo in (False, True):
            out = subprocess.run([sys.executable, __file__, "--empty-loop", kind, str(int(fifo)), "--empty-s",
                                  str(a.empty_s), "--rate", str(a.rate)], capture_output=True, text=True, check=True)
            loops[(kind, fifo)] = json.loads(out.stdout.strip().splitlines()[-1])
    period_us = 1e6 / a.rate
    rows = [("session (active, view on)", s["timing"], s["realtime"]["sched"] + "; " + s["realtime"]["affinity"])]
    for (kind, fifo), st in loops.items():
        name = f"empty: {'sleep' if kind == 'sleep' else 'sleep+spin'}{' +FIFO+affinity' if fifo else ''}"
        rows.append((name, st, f"{st['sched']}; {st['affinity']}"))
    print(f"\n{'loop':34s} {'ticks':>7s} {'median':>8s} {'p99':>9s} {'p99.9':>10s} {'max':>10s} {'overruns':>8s}  "
          f"scheduling   (period error, us)")
    for name, st, sch in rows:
        print(f"{name:34s} {st['ticks']:7d} {st['median_us']:8.1f} {st['p99_us']:9.1f} {st['p999_us']:10.1f} "
              f"{st['max_us']:10.1f} {st['overruns']:8d}  {sch}")
    c, w = s["compute_us"], s["tick_us"]
    print(f"\nper-tick compute of the pipeline (read -> safety -> loop -> command), training ticks: median {c[0]:.1f}, "
          f"p99 {c[1]:.1f}, p99.9 {c[2]:.1f}, max {c[3]:.1f} us")
    print(f"whole tick incl. the sim's physics step (MuJoCo + virtual subject): median {w[0]:.1f}, p99 {w[1]:.1f}, "
          f"p99.9 {w[2]:.1f}, max {w[3]:.1f} us")
    print(f"session process CPU use: {s['cpu_s']:.1f} s in {s['wall_s']:.1f} s wall "
          f"({100 * s['cpu_s'] / s['wall_s']:.0f} % of one CPU, includes start-up, calibration and the writer)")
    print(f"session ended {s['end_state']} ({s['reason']}), exit {s['exit']}, {s['ticks_recorded']} ticks recorded, "
          f"live view frames seen {s['view_frames']}")
    fifo = s["realtime"]["sched"].startswith("SCHED_FIFO")
    base = loops[("spin", fifo)]
    st = s["timing"]
    targets = [
        ("p99 period error <= 50 us", st["p99_us"] <= 50.0, f"{st['p99_us']:.1f} us"),
        (f"p99.9 within 1.5x of the empty sleep+spin loop{' +FIFO' if fifo else ''}",
         st["p999_us"] <= 1.5 * base["p999_us"], f"{st['p999_us']:.1f} vs {base['p999_us']:.1f} us"),
        ("overruns within 1.5x of that loop (per tick)",
         st["overruns"] / st["ticks"] <= 1.5 * max(base["overruns"], 1) / base["ticks"],
         f"{st['overruns']}/{st['ticks']} vs {base['overruns']}/{base['ticks']}"),
        ("compute <= 10 % of the period at p99", c[1] <= 0.1 * period_us, f"{c[1]:.1f} of {period_us:.0f} us"),
    ]
    print("\ntargets:")
    for name, ok, fig in targets:
        print(f"  {'MET    ' if ok else 'NOT MET'}  {name}: {fig}")


if __name__ == "__main__":
    main()
