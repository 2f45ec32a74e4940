"""Operator console benchmark: does a browser streaming the live page disturb the 1 kHz loop?

One ``ewrehab console`` server; real-time sessions (active, elbow, ``--duration`` s of training)
run one after the other in the same run, alternating without any page open and with Debian's
chromium (headless, Playwright) on the live page receiving ~30 frames a second. For each: the
loop's period error median / p99 / p99.9 / max (µs) and overruns from the session's own timing
(index metrics). The browser sessions end with the e-stop pressed in the browser: the time
until the page showed the safe stop, and the supervisor's time from detection to zero torque.
The issue's target: p99 with the browser within 1.2x of p99 without.

With ``--browser-cpu N`` chromium is pinned to CPU N (the loop goes to ``--cpu``): the
deployment that keeps the browser off the loop's CPU.

Usage: python bench/console.py [--duration 20] [--pairs 2] [--cpu 1] [--browser-cpu 0]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "tests"))
from common import cpu_name, load_note  # noqa: E402
from console_helpers import QUICK, ConsoleServer  # noqa: E402

from ewrehab.console.browser import CHROMIUM_FLAGS, TOUCH_SCREEN, chromium_path  # noqa: E402


def one_session(srv: ConsoleServer, duration: float, page=None) -> dict:
    status, r = srv.post("/api/session", {"mode": "active", "joint": "elbow", "duration_s": duration, **QUICK})
    if status != 200:
        raise SystemExit(f"start refused: {r}")
    sid = r["session_id"]
    out = {"browser": page is not None}
    if page is not None:
        page.goto(srv.base + "/live")
        page.wait_for_function("document.getElementById('live-state').textContent === 'training'", timeout=300_000)
        n0 = page.evaluate("window.ewLiveFrames()")
        t0 = time.monotonic()
        time.sleep(duration - 1.0)
        out["frames_per_s"] = (page.evaluate("window.ewLiveFrames()") - n0) / (time.monotonic() - t0)
        page.click("#estop")
        page.wait_for_function("window.ewEstopResult !== null", timeout=10_000)
        out["estop"] = page.evaluate("window.ewEstopResult")
        page.goto(srv.base + "/patients")
    srv.wait_state(("stopped", "fault"), timeout_s=duration + 180)
    while srv.get(f"/api/sessions/{sid}")[1]["state"] == "running":
        time.sleep(0.1)
    out["timing"] = srv.get(f"/api/sessions/{sid}")[1]["metrics"]["timing"]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0, help="training time per session, s")
    ap.add_argument("--pairs", type=int, default=2, help="sessions without and with the browser, alternating")
    ap.add_argument("--cpu", type=int, default=-1, help="pin the loop to this CPU (session.cpu); -1: no affinity")
    ap.add_argument("--browser-cpu", type=int, default=-1, help="pin the server and chromium to this CPU; -1: no affinity")
    a = ap.parse_args()
    exe = chromium_path()
    if exe is None:
        raise SystemExit("Debian's chromium is needed (apt-get install chromium)")
    from playwright.sync_api import sync_playwright


    print(f"# console benchmark: {cpu_name()}; {load_note()}; loop cpu {a.cpu}; browser cpu "
          f"{a.browser_cpu}; {a.duration:g} s sessions")
    from ewrehab.runtime.config import default_toml

    with tempfile.TemporaryDirectory() as tmp:
        cfg = Path(tmp) / "console.toml"
        toml = default_toml()
        assert "\ncpu = -1" in toml
        cfg.write_text(toml.replace("\ncpu = -1", f"\ncpu = {a.cpu}"))
        srv = ConsoleServer(Path(tmp) / "data", "--config", str(cfg))
        try:
            srv.post("/api/patients", {"id": "P-bench"})
            if a.browser_cpu >= 0:
                os.sched_setaffinity(0, {a.browser_cpu})  # inherited by chromium (the server was started before)
            with sync_playwright() as p:
                ctx = p.chromium.launch_persistent_context(str(Path(tmp) / "profile"), executable_path=exe,
                                                           args=list(CHROMIUM_FLAGS), headless=True,
                                                           viewport=TOUCH_SCREEN)
                page = ctx.new_page()
                page.goto(srv.base + "/patients")
                runs = [one_session(srv, a.duration, page if k % 2 else None) for k in range(2 * a.pairs)]
                ctx.close()
        finally:
            srv.stop()
    print(f"{'browser':8s} {'ticks':>7s} {'median':>7s} {'p99':>7s} {'p99.9':>7s} {'max':>8s} {'overruns':>8s}  (period error, us)")
    for r in runs:
        t = r["timing"]
        extra = ""
        if r["browser"]:
            e = r["estop"]
            extra = (f"  {r['frames_per_s']:.1f} frames/s; e-stop: page showed the safe stop {e['browser_ms']:.0f} ms "
                     f"after the button, supervisor {e['supervisor_ms']:.1f} ms")
        print(f"{'on' if r['browser'] else 'off':8s} {t['ticks']:7d} {t['median_us']:7.1f} {t['p99_us']:7.1f} "
              f"{t['p999_us']:7.1f} {t['max_us']:8.1f} {t['overruns']:8d}{extra}")
    off = np.array([r["timing"]["p99_us"] for r in runs if not r["browser"]])
    on = np.array([r["timing"]["p99_us"] for r in runs if r["browser"]])
    print("p99 ratio with / without the browser, pair by pair: " + ", ".join(f"{x:.2f}x" for x in on / off))
    for name, f in (("median", np.median), ("mean", np.mean)):
        ratio = float(f(on) / f(off))
        print(f"p99 with the browser / without ({name} of {len(on)} and {len(off)}): {f(on):.1f} / {f(off):.1f} us "
              f"= {ratio:.2f}x ({'within' if ratio <= 1.2 else 'NOT within'} 1.2x)")


if __name__ == "__main__":
    main()
