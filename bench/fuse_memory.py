"""Peak memory and wall time of `ewrehab fuse` on a long synthetic recording, streamed in blocks
(the CLI) against the whole recording in memory (load_recording + one process_block, as fuse
did before it read in blocks), each in its own process so that peak RSS is its own.

    python bench/fuse_memory.py --hours 2 --fs-hz 2000 [--keep DIR]

The recording is the virtual subject's pulse protocol (60 s at the given rate), tiled to the
length asked for with a continuous time column, written as CSV.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import cpu_name, load_note  # noqa: E402

IN_MEMORY = """
import sys
from ewrehab.offline import Calibration
from ewrehab.fusion.chain import FusedChannel, IntentionChain
from ewrehab.io.recordings import load_recording
from ewrehab.offline import _chain_config
cal = Calibration.load(sys.argv[2])
rec = load_recording(sys.argv[1], ["biceps"], "force")
cc = _chain_config(fs_hz=rec.fs_hz, rms_window_ms=cal.rms_window_ms, notch_hz=cal.notch_hz, min_duration_ms=20.0)
chain = IntentionChain(cc, [FusedChannel("force", [(0, cal.models[0])])], n_emg=1)
chain.reset(f0=float(rec.force[0]))
res = chain.process_block(rec.emg, f_measured=rec.force.reshape(-1, 1))
import pandas as pd
pd.DataFrame({"time_s": rec.t, "force_n": rec.force, "emg_force_n": res.f_emg[:, 0], "fused_n": res.fused[:, 0],
              "intent": res.intent[:, 0]}).to_csv(sys.argv[3], index=False)
"""


def write_recording(path: Path, hours: float, fs: float) -> int:
    from ewrehab.subject.virtual import VirtualSubject

    frame = VirtualSubject(seed=3).simulate(n_cycles=20, fs_hz=fs).to_frame()
    piece = frame[["biceps_v", "force_n"]].to_numpy()
    n_total = int(hours * 3600 * fs)
    with open(path, "w") as fh:
        fh.write("time_s,biceps_v,force_n\n")
        done = 0
        while done < n_total:
            m = min(len(piece), n_total - done)
            t = (done + np.arange(m)) / fs
            np.savetxt(fh, np.column_stack([t, piece[:m]]), delimiter=",", fmt=["%.6f", "%.6e", "%.5f"])
            done += m
    return n_total


def peak_of(cmd: list[str]) -> tuple[float, float]:
    """Wall s and peak RSS (MB) of a child process (measured by a grandparent of its own)."""
    code = ("import resource, subprocess, sys, time; t = time.perf_counter(); "
            "subprocess.run(sys.argv[1:], check=True, stdout=subprocess.DEVNULL); "
            "print(time.perf_counter() - t, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024)")
    out = subprocess.run([sys.executable, "-c", code, *cmd], check=True, capture_output=True, text=True).stdout
    wall, mb = map(float, out.split())
    return wall, mb


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=2.0)
    ap.add_argument("--fs-hz", type=float, default=2000.0)
    ap.add_argument("--keep", type=Path, default=None, help="folder to keep (and reuse) the recording in")
    ap.add_argument("--skip-in-memory", action="store_true")
    args = ap.parse_args()
    print(f"{cpu_name()}; {load_note()}")
    with tempfile.TemporaryDirectory() as tmp:
        d = args.keep or Path(tmp)
        d.mkdir(parents=True, exist_ok=True)
        rec = d / f"long_{args.hours:g}h_{args.fs_hz:g}hz.csv"
        if not rec.is_file():
            t0 = time.perf_counter()
            n = write_recording(rec, args.hours, args.fs_hz)
            print(f"wrote {rec.name}: {n} samples, {rec.stat().st_size / 1e6:.0f} MB in {time.perf_counter() - t0:.0f} s")
        short = d / "calibration.csv"
        write_recording(short, 60 / 3600, args.fs_hz)
        model = d / "model.json"
        exe = [str(Path(sys.executable).parent / "ewrehab")]
        subprocess.run(exe + ["calibrate", str(short), "--emg", "biceps_v", "--force", "force_n", "--out", str(model)],
                       check=True, stdout=subprocess.DEVNULL)
        wall, mb = peak_of(exe + ["fuse", str(rec), "--model", str(model), "--out", str(d / "fused.csv")])
        print(f"fuse, streamed in blocks (CLI):        peak RSS {mb:7.0f} MB, {wall:6.1f} s")
        if not args.skip_in_memory:
            wall, mb = peak_of([sys.executable, "-c", IN_MEMORY, str(rec), str(model), str(d / "fused_mem.csv")])
            print(f"whole recording in memory (baseline):  peak RSS {mb:7.0f} MB, {wall:6.1f} s")


if __name__ == "__main__":
    main()
