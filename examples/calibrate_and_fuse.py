"""Calibrate a biceps force model on a lab recording and fuse the recording with it.

    python examples/calibrate_and_fuse.py session.csv --emg "Biceps (mV)" --force "Load (N)" [--from 0 --to 60]

Without a recording it makes one from the virtual subject (demo.csv) first. Prints the model,
what the loader repaired, and the lead of the fused intention over the force alone (Eq 31);
writes model.json, fused.csv and fused_events.csv beside the recording.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import ewrehab


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("recording", nargs="?", type=Path)
    ap.add_argument("--emg", default="biceps_v")
    ap.add_argument("--force", default="force_n")
    ap.add_argument("--from", dest="from_s", type=float, default=None, help="calibrate from this time, s")
    ap.add_argument("--to", dest="to_s", type=float, default=None, help="calibrate up to this time, s")
    ap.add_argument("--gain", type=float, default=0.4)
    args = ap.parse_args()
    rec = args.recording
    if rec is None:
        from ewrehab.subject.virtual import VirtualSubject

        rec = Path("demo.csv")
        VirtualSubject(seed=1).simulate(n_cycles=12).to_frame()[["time_s", "biceps_v", "force_n"]].to_csv(rec, index=False)
    try:
        cal = ewrehab.calibrate(rec, emg=args.emg, force=args.force, from_s=args.from_s, to_s=args.to_s)
        model_path = rec.with_name("model.json")
        cal.save(model_path)
        m = cal.models[0]
        print(f"model: F = {m.coef_[0]:.3g} + {m.coef_[1]:.3g} RMS + {m.coef_[2]:.3g} RMS^2, R^2 = {m.r2_:.3f}")
        res = ewrehab.fuse(rec, model_path, rec.with_name("fused.csv"), gain=args.gain)
    except ewrehab.UserInputError as e:
        raise SystemExit(f"error: {e}") from None
    for note in cal.notes + res.notes:
        print(f"note: {note}")
    for c in res.channels:
        i = c.indicators
        print(f"{c.name}: {i.cycles} cycles, lead {1e3 * i.lead_time_s:.1f} ms (start {1e3 * i.start_lead_s:.1f}, "
              f"end {1e3 * i.end_lead_s:.1f}), false onsets {i.false_onsets}")
    print(f"wrote {model_path}, {res.out} and {res.events}")


if __name__ == "__main__":
    main()
