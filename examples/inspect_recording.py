"""Show how ewrehab reads a recording: rate, channels, duration, and every repair or assumption.

    python examples/inspect_recording.py FILE --emg NAME [--emg NAME ...] [--force NAME] [--fs-hz 1000] [--no-time]

Use it on a new lab's export before calibrating: it reads the file block by block (any
length) and fails with the same one-line messages as the CLI.
"""

from __future__ import annotations

import argparse

import numpy as np

import ewrehab


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("recording")
    ap.add_argument("--emg", action="append", required=True)
    ap.add_argument("--force", default=None)
    ap.add_argument("--fs-hz", type=float, default=None)
    ap.add_argument("--emg-unit", default=None)
    ap.add_argument("--no-time", action="store_true")
    args = ap.parse_args()
    try:
        reader = ewrehab.open_recording(args.recording, args.emg, args.force, fs_hz=args.fs_hz,
                                        emg_unit=args.emg_unit, no_time=args.no_time, extras=False)
        peak = np.zeros(len(reader.emg_names))
        for block in reader.blocks():
            peak = np.maximum(peak, np.abs(block.emg).max(axis=0))
    except ewrehab.UserInputError as e:
        raise SystemExit(f"error: {e}") from None
    print(f"{reader.source}: {reader.n_samples} samples at {reader.fs_hz:g} Hz ({reader.duration_s:.3f} s)")
    unit = "V" if reader.emg_unit == "V" else "counts"
    for name, p in zip(reader.emg_names, peak):
        print(f"  sEMG {name}: peak |x| = {p:.4g} {unit}")
    for note in reader.notes:
        print(f"note: {note}")


if __name__ == "__main__":
    main()
