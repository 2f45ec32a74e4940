"""The intention chain one tick at a time, as the robot runs it, on a recorded session.

    python examples/robot_loop.py session.csv model.json [--emg biceps_v --force force_n]

Each tick takes one sEMG sample (V) and one measured force (N) and returns the fused force and
the intent (-1, 0, +1); this is the loop a controller would sit behind.
"""

from __future__ import annotations

import argparse

import ewrehab


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("recording")
    ap.add_argument("model")
    ap.add_argument("--emg", default=None, help="sEMG column (default: the model's)")
    ap.add_argument("--force", default=None, help="force column (default: the model's)")
    args = ap.parse_args()
    try:
        cal = ewrehab.Calibration.load(args.model)
        model = cal.models[0]
        rec = ewrehab.load_recording(args.recording, [args.emg or model.muscle], args.force or cal.force_columns[0])
        config = ewrehab.ChainConfig(fs_hz=rec.fs_hz, rms_window_ms=cal.rms_window_ms, notch_hz=cal.notch_hz,
                                     min_duration_ms=20.0)
    except ewrehab.UserInputError as e:
        raise SystemExit(f"error: {e}") from None
    chain = ewrehab.IntentionChain(config, [ewrehab.FusedChannel("elbow", [(0, model)])], n_emg=1)
    chain.reset(f0=rec.force[0])
    lay = chain.layout
    intent_was = 0
    for i in range(len(rec.t)):
        y = chain.step(rec.emg[i], f_measured=rec.force[i : i + 1])
        intent = int(y[lay["intent"]][0])
        if intent != intent_was:
            print(f"t = {rec.t[i]:7.3f} s: intent {intent:+d}, fused {y[lay['fused']][0]:6.2f} N, "
                  f"measured {rec.force[i]:6.2f} N")
            intent_was = intent


if __name__ == "__main__":
    main()
