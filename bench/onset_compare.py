"""Compare ewrehab's active-segment detector with BioSPPy and NeuroKit2 onset detectors.

Signals: seeded synthetic bursts with known on/offsets (1 kHz and 1926 Hz), and the real
recordings in ``<repo>/../shared/data`` (skipped when absent). Every signal is band-passed with
:func:`ewrehab.sensing.emg_filter.filter_emg` (20-450 Hz) and every detector gets the same
filtered signal and the same rest interval. On the synthetic signals each method is scored
against the truth; on the real ones each library method is scored against ours.

Agreement per (signal, reference, method): segments are paired one-to-one, greedily by the
smallest onset difference, when their onsets are within ``--tol-ms`` (200 ms); precision =
pairs / method's segments, recall = pairs / reference segments, F1; median |onset difference|
and |offset difference| over the pairs (ms); and the Jaccard index of the active samples.

Dev/benchmark only: BioSPPy and NeuroKit2 are never imported by the runtime package.

    python bench/onset_compare.py [--out docs/table.md]
"""

from __future__ import annotations

import argparse
import time
import warnings
from pathlib import Path

import numpy as np

from ewrehab.sensing.emg_filter import filter_emg
from ewrehab.sensing.segments import extract_segments

import neurokit2 as nk  # noqa: E402
from biosppy.signals import emg as bemg  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / ".." / "shared" / "data"

Segments = list[tuple[float, float]]


# ----------------------------------------------------------------------------- signals
def synthetic(fs: float, seed: int, duration_s: float = 60.0):
    """Filtered noise, rest SD 1, bursts of 0.3-2 s at 2-6x with a +-30 % 2 Hz wobble; truth."""
    rng = np.random.default_rng(seed)
    t, truth = 3.0, []
    while t < duration_s - 3.0:
        d = rng.uniform(0.3, 2.0)
        truth.append((t, t + d))
        t += d + rng.uniform(0.6, 2.5)
    n = int(round(duration_s * fs))
    tt = np.arange(n) / fs
    gain = np.ones(n)
    for a, b in truth:
        sl = slice(int(round(a * fs)), int(round(b * fs)))
        gain[sl] = rng.uniform(2.0, 6.0) * (1.0 + 0.3 * np.sin(2 * np.pi * 2.0 * tt[sl] + rng.uniform(0, 6.3)))
    x = filter_emg(rng.normal(size=n) * gain, fs)
    truth = [(round(a * fs) / fs, round(b * fs) / fs) for a, b in truth]
    return x, truth


def real_signals():
    """(name, filtered signal, fs, rest interval s); rest intervals chosen by eye from the envelope."""
    out = []
    if not DATA.is_dir():
        return out
    for f, rest in [("emg.txt", (2.0, 10.0)), ("emg_1.txt", (3.0, 14.0))]:
        x = np.loadtxt(DATA / "biosppy" / f, comments="#")  # 12-bit ADC counts, 1 kHz
        out.append((f"biosppy/{f}", filter_emg(x - np.median(x), 1000.0), 1000.0, rest))
    k = np.loadtxt(DATA / "kineticstoolkit" / "emg_biceps_brachii.csv", delimiter=",", skiprows=1)
    fs = (len(k) - 1) / (k[-1, 0] - k[0, 0])
    out.append(("kineticstoolkit biceps", filter_emg(k[:, 1] - np.median(k[:, 1]), fs), fs, (2.72, 3.22)))
    for f, rest in [("5Nsen", {0: (12.0, 13.4), 2: (12.0, 13.4)}), ("3Asen", {0: (0.3, 2.2), 2: (0.3, 1.7)})]:
        u = np.loadtxt(DATA / "uci_lower_limb" / f"{f}.txt", skiprows=7)  # mV, 1 kHz
        for c, name in [(0, "RF"), (2, "VM")]:
            out.append((f"uci {f} {name}", filter_emg(u[:, c], 1000.0), 1000.0, rest[c]))
    return out


# ----------------------------------------------------------------------------- methods
def runs(mask: np.ndarray, fs: float) -> Segments:
    m = np.r_[False, mask.astype(bool), False]
    d = np.flatnonzero(np.diff(m.astype(np.int8)))
    return [(a / fs, b / fs) for a, b in zip(d[0::2], d[1::2])]


def pairs_from_union(idx: np.ndarray, n: int, fs: float) -> Segments:
    """BioSPPy state-machine detectors return sorted on/off indices alternately."""
    idx = np.asarray(idx, dtype=np.int64)
    on, off = idx[0::2], idx[1::2]
    if len(off) < len(on):
        off = np.r_[off, n]
    return [(a / fs, b / fs) for a, b in zip(on, off)]


def _ma_rest_stats(rest: np.ndarray, size: int) -> dict:
    mv = np.convolve(np.abs(rest - rest.mean()), np.ones(size) / size, mode="valid")
    return {"mean": float(mv.mean()), "std_dev": float(mv.std())}


def ours(x, fs, rest):
    return extract_segments(x, fs, rest=rest)


def hodges_bui(x, fs, rest):
    """BioSPPy Hodges-Bui: 50 ms rectified moving average >= rest mean + 3 SD (no duration rule)."""
    size = int(round(0.05 * fs))
    r = x[int(rest[0] * fs) : int(rest[1] * fs)]
    out = bemg.hodges_bui_onset_detector(x, rest=_ma_rest_stats(r, size), sampling_rate=fs, size=size, threshold=3)
    mask = np.zeros(len(x), bool)
    tf = np.asarray(out["processed"])
    mask[size // 2 : size // 2 + len(tf)] = tf >= 3
    return runs(mask, fs)


def lidierth(x, fs, rest):
    """BioSPPy Lidierth: same test function, >= 50 ms to change state, 10 ms excursions tolerated."""
    size = int(round(0.05 * fs))
    r = x[int(rest[0] * fs) : int(rest[1] * fs)]
    out = bemg.lidierth_onset_detector(
        x,
        rest=_ma_rest_stats(r, size),
        sampling_rate=fs,
        size=size,
        threshold=3,
        active_state_duration=int(round(0.05 * fs)),
        fail_size=int(round(0.01 * fs)),
    )
    return pairs_from_union(out["onsets"], len(x), fs)


def bonato(x, fs, rest):
    """BioSPPy Bonato: (x1^2 + x2^2)/var_rest >= 7.74 (chi2(2) tail 2 %), 100 ms to change state.

    State changes tolerate 10 ms of the other side unless 6 ms return; these durations were
    picked on the 1 kHz synthetic signal (30 ms with a single sample back fragments bursts).
    """
    r = x[int(rest[0] * fs) : int(rest[1] * fs)]
    out = bemg.bonato_onset_detector(
        x,
        rest=r,
        sampling_rate=fs,
        threshold=7.74,
        active_state_duration=int(round(0.1 * fs / 2)),
        samples_above_fail=int(round(0.006 * fs / 2)),
        fail_size=int(round(0.01 * fs / 2)),
    )
    return pairs_from_union(out["onsets"], len(x), fs)


def _nk_amplitude(x, fs, rest):
    """nk.emg_amplitude (TKEO + 8 Hz linear envelope) of x in rest-SD units.

    Scaling matters for 'mixture': sklearn's reg_covar (1e-6) swamps the variance of an
    amplitude in V^2 or mV^2 and the mixture degenerates.
    """
    z = x / np.std(x[int(rest[0] * fs) : int(rest[1] * fs)])
    return nk.emg_amplitude(z, sampling_rate=int(round(fs)))


def nk_threshold(x, fs, rest):
    """NeuroKit2 'threshold' on the nk amplitude, threshold rest mean + 3 SD, 50 ms minimum."""
    amp = _nk_amplitude(x, fs, rest)
    r = amp[int(rest[0] * fs) : int(rest[1] * fs)]
    _, info = nk.emg_activation(
        emg_amplitude=amp, sampling_rate=int(round(fs)), method="threshold", threshold=r.mean() + 3 * r.std()
    )
    return [(a / fs, b / fs) for a, b in zip(info["EMG_Onsets"], info["EMG_Offsets"])]


def nk_mixture(x, fs, rest):
    """NeuroKit2 'mixture' (2-component Gaussian mixture on the amplitude, p >= 0.33; no rest used)."""
    amp = _nk_amplitude(x, fs, rest)
    _, info = nk.emg_activation(emg_amplitude=amp, sampling_rate=int(round(fs)), method="mixture")
    return [(a / fs, b / fs) for a, b in zip(info["EMG_Onsets"], info["EMG_Offsets"])]


METHODS = {
    "ewrehab": ours,
    "biosppy hodges_bui": hodges_bui,
    "biosppy lidierth": lidierth,
    "biosppy bonato": bonato,
    "nk threshold": nk_threshold,
    "nk mixture": nk_mixture,
}


# ----------------------------------------------------------------------------- agreement
def agreement(ref: Segments, test: Segments, n: int, fs: float, tol_s: float) -> dict:
    cand = sorted(
        (abs(t[0] - r[0]), i, j) for i, r in enumerate(ref) for j, t in enumerate(test) if abs(t[0] - r[0]) <= tol_s
    )
    used_i, used_j, pairs = set(), set(), []
    for _, i, j in cand:
        if i not in used_i and j not in used_j:
            used_i.add(i)
            used_j.add(j)
            pairs.append((ref[i], test[j]))
    tp = len(pairs)
    p = tp / len(test) if test else float("nan")
    r = tp / len(ref) if ref else float("nan")
    f1 = 2 * tp / (len(ref) + len(test)) if ref or test else float("nan")

    def mask(segs):
        m = np.zeros(n, bool)
        for a, b in segs:
            m[int(round(a * fs)) : int(round(b * fs))] = True
        return m

    ma, mb = mask(ref), mask(test)
    union = np.count_nonzero(ma | mb)
    return {
        "n_ref": len(ref),
        "n": len(test),
        "P": p,
        "R": r,
        "F1": f1,
        "on": 1e3 * np.median([abs(t[0] - s[0]) for s, t in pairs]) if pairs else float("nan"),
        "off": 1e3 * np.median([abs(t[1] - s[1]) for s, t in pairs]) if pairs else float("nan"),
        "J": np.count_nonzero(ma & mb) / union if union else float("nan"),
    }


def fmt(v, spec):
    return "–" if isinstance(v, float) and np.isnan(v) else format(v, spec)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, help="also write the markdown table here")
    ap.add_argument("--tol-ms", type=float, default=200.0, help="onset tolerance for pairing segments, ms")
    args = ap.parse_args(argv)
    tol = args.tol_ms / 1e3
    t0 = time.perf_counter()
    warnings.filterwarnings("ignore", message="No events found")  # NeuroKit2, on segment-free stretches

    rows = []
    for fs, seed in [(1000.0, 1), (1926.0, 2)]:
        x, truth = synthetic(fs, seed)
        name = f"synthetic {fs:g} Hz ({len(truth)} bursts)"
        for m, f in METHODS.items():
            rows.append((name, "truth", m, agreement(truth, f(x, fs, (0.2, 2.8)), len(x), fs, tol)))
    for name, x, fs, rest in real_signals():
        ref = ours(x, fs, rest)
        for m, f in METHODS.items():
            if m != "ewrehab":
                rows.append((f"{name} ({fs:.0f} Hz)", "ewrehab", m, agreement(ref, f(x, fs, rest), len(x), fs, tol)))

    head = "| signal | reference | method | n ref | n | P | R | F1 | med abs Δon (ms) | med abs Δoff (ms) | Jaccard |"
    lines = [head, "|" + "---|" * 11]
    for sig, ref, m, a in rows:
        lines.append(
            f"| {sig} | {ref} | {m} | {a['n_ref']} | {a['n']} | {fmt(a['P'], '.2f')} | {fmt(a['R'], '.2f')} | "
            f"{fmt(a['F1'], '.2f')} | {fmt(a['on'], '.0f')} | {fmt(a['off'], '.0f')} | {fmt(a['J'], '.2f')} |"
        )
    if not DATA.is_dir():
        lines.append(f"\n(real recordings skipped: {DATA} not found)")
    table = "\n".join(lines)
    print(table)
    print(f"\n{time.perf_counter() - t0:.1f} s, pairing tolerance {args.tol_ms:g} ms")
    if args.out:
        args.out.write_text(table + "\n")


if __name__ == "__main__":
    main()
