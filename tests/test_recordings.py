"""Recordings: CSV/Parquet/XDF round trips at several rates, units, bad input, real files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from ewrehab.errors import UserInputError
from ewrehab.io.recordings import Recording, load_recording, save_recording
from ewrehab.io.xdf_write import XdfStream, write_xdf

SHARED = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
RATES = [500.0, 1000.0, 2000.0, 1926.0]


def make_rec(fs: float, seconds: float = 2.0, seed: int = 0) -> Recording:
    rng = np.random.default_rng(seed)
    n = int(round(fs * seconds))
    t = np.arange(n) / fs
    emg = rng.normal(0.0, 1e-4, (n, 2)) * (1 + np.sin(2 * np.pi * 0.5 * t))[:, None]
    force = 10.0 + 5.0 * np.sin(2 * np.pi * 0.7 * t)
    angle = 30.0 * np.sin(2 * np.pi * 0.2 * t)
    return Recording(fs, t, emg, ["biceps", "triceps"], force, "synthetic", extra={"angle_deg": angle})


def one_line_error(match: str, *args, **kwargs) -> str:
    with pytest.raises(UserInputError, match=match) as e:
        load_recording(*args, **kwargs)
    msg = str(e.value)
    assert "\n" not in msg and msg
    return msg


def write_csv(path: Path, cols: dict, **kw) -> Path:
    pd.DataFrame(cols).to_csv(path, index=False, **kw)
    return path


# ---------------------------------------------------------------- round trips


@pytest.mark.parametrize("fs", RATES)
@pytest.mark.parametrize("ext", [".csv", ".tsv", ".parquet", ".xdf"])
def test_round_trip(tmp_path, fs, ext):
    rec = make_rec(fs)
    path = tmp_path / f"rec{ext}"
    save_recording(rec, path)
    got = load_recording(path, ["biceps", "triceps"], "force", min_duration_s=1.0)
    assert got.fs_hz == fs
    assert got.emg_names == ["biceps", "triceps"]
    assert got.emg.shape == rec.emg.shape and got.emg.flags.c_contiguous
    np.testing.assert_array_equal(got.emg, rec.emg)
    np.testing.assert_allclose(got.force, rec.force, rtol=0, atol=1e-12)
    np.testing.assert_allclose(got.t, rec.t, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(got.extra["angle_deg"], rec.extra["angle_deg"])
    assert got.t[0] == 0.0 and got.emg_unit == "V"
    assert got.notes == []


@pytest.mark.parametrize("fs", RATES)
def test_xdf_separate_force_stream_is_aligned(tmp_path, fs):
    """Force at 500 Hz on its own clock (offset by a ClockOffset chunk), starting later and
    ending earlier than the sEMG: it is interpolated onto the sEMG timestamps and both are cut."""
    n = int(fs * 3)
    t_emg = 100.0 + np.arange(n) / fs
    emg = np.random.default_rng(1).normal(0, 0.1, (n, 2))  # mV
    t_f = 100.5 + np.arange(1000) / 500.0  # 100.5 .. 102.498 s (true clock)
    force = 2.0 + 0.3 * (t_f - 100.0)  # linear in time, kN: interpolation must be exact
    offset = 0.25  # the force device's clock runs 0.25 s behind
    streams = [
        XdfStream("Amp", "EMG", ["biceps", "triceps"], emg, t_emg, fs, ["mV", "mV"]),
        XdfStream("Handle", "Force", ["fz"], force[:, None], t_f - offset, 500.0, ["kN"], "double64",
                  clock_offsets=[(100.0, offset), (101.0, offset), (102.0, offset)]),
        XdfStream("Markers", "Markers", ["event"], [["go"], ["stop"]], np.array([100.6, 102.0]), 0.0,
                  channel_format="string"),
    ]  # fmt: skip
    path = tmp_path / "rec.xdf"
    write_xdf(path, streams)
    got = load_recording(path, ["biceps", "triceps"], "fz")
    assert got.fs_hz == fs
    inside = (t_emg >= t_f[0] - 1e-9) & (t_emg <= t_f[-1] + 1e-9)
    assert len(got.t) == inside.sum()
    np.testing.assert_allclose(got.emg, emg[inside] * 1e-3, rtol=1e-6)  # float32 in the file
    np.testing.assert_allclose(got.force, 1e3 * (2.0 + 0.3 * (t_emg[inside] - 100.0)), rtol=1e-9)
    assert any("interpolated" in s for s in got.notes) and any("cut to" in s for s in got.notes)


def test_xdf_label_in_two_streams_prefers_stream_type(tmp_path):
    n = 2000
    t = np.arange(n) / 1000.0
    a, b = np.ones((n, 1)), 2 * np.ones((n, 1))
    streams = [
        XdfStream("Aux", "Misc", ["ch1"], a, t, 1000.0, ["V"]),
        XdfStream("Amp", "EMG", ["ch1"], b, t, 1000.0, ["V"]),
        XdfStream("Load", "Force", ["ch1"], 3 * a, t, 1000.0, ["N"]),
    ]
    path = tmp_path / "rec.xdf"
    write_xdf(path, streams)
    got = load_recording(path, ["ch1"], "ch1")
    assert got.emg[0, 0] == 2.0 and got.force[0] == 3.0
    got = load_recording(path, ["Aux/ch1"], "Load/ch1")
    assert got.emg[0, 0] == 1.0 and got.force[0] == 3.0


def test_xdf_unit_not_understood_is_overridden_by_flag(tmp_path):
    t = np.arange(1000) / 1000.0
    write_xdf(tmp_path / "r.xdf", [XdfStream("Amp", "EMG", ["b"], np.ones((1000, 1)), t, 1000.0, ["a.u."])])
    one_line_error("unknown sEMG unit 'a.u.' in column 'b \\(a.u.\\)'", tmp_path / "r.xdf", ["b"])
    got = load_recording(tmp_path / "r.xdf", ["b"], emg_unit="mV")
    assert got.emg[0, 0] == pytest.approx(1e-3) and "taken as mV" in got.notes[0]


def test_xdf_irregular_stream_rate_from_timestamps(tmp_path):
    t = 5.0 + np.arange(3000) / 1926.0
    path = tmp_path / "rec.xdf"
    write_xdf(path, [XdfStream("Amp", "EMG", ["biceps"], np.zeros((3000, 1)), t, 0.0, ["microvolts"])])
    got = load_recording(path, ["biceps"])
    assert got.fs_hz == 1926.0 and got.force is None


# ---------------------------------------------------------------- units


@pytest.mark.parametrize(
    ("name", "flag", "scale"),
    [
        ("biceps_mv", None, 1e-3),
        ("Biceps (mV)", None, 1e-3),
        ("biceps [uV]", None, 1e-6),
        ("biceps_v", None, 1.0),
        ("biceps", "mV", 1e-3),
        ("biceps", "uV", 1e-6),
        ("biceps_mv", "mV", 1e-3),
    ],
)
def test_emg_unit_by_suffix_and_flag(tmp_path, name, flag, scale):
    x = np.linspace(-1, 1, 1000)
    path = write_csv(tmp_path / "r.csv", {"time_s": np.arange(1000) / 1000.0, name: x, "force_kn": x + 2})
    got = load_recording(path, ["biceps"], "force", emg_unit=flag)
    np.testing.assert_allclose(got.emg[:, 0], x * scale, rtol=1e-15)
    np.testing.assert_allclose(got.force, (x + 2) * 1e3, rtol=1e-15)
    assert got.emg_names == [name.split("_")[0].split(" ")[0]]


def test_force_unit_flag_and_time_in_ms(tmp_path):
    path = write_csv(tmp_path / "r.csv", {"time_ms": np.arange(2000) * 0.5, "emg_v": np.zeros(2000), "load": np.ones(2000)})
    got = load_recording(path, ["emg"], "load", force_unit="kN")
    assert got.fs_hz == 2000.0 and got.force[0] == 1000.0


def test_counts_are_marked(tmp_path):
    path = write_csv(tmp_path / "r.csv", {"t": np.arange(1000) / 1000.0, "emg": np.full(1000, 2048.0)})
    got = load_recording(path, ["emg"], emg_unit="counts")
    assert got.emg_unit == "counts" and got.emg[0, 0] == 2048.0
    save_recording(got, tmp_path / "c.csv")
    assert load_recording(tmp_path / "c.csv", ["emg"]).emg_unit == "counts"


def test_rate_from_fs_without_time_column_and_semicolons(tmp_path):
    path = tmp_path / "r.txt"
    path.write_text("biceps_mv;triceps_mv\n" + "".join(f"{i * 0.001};{-i * 0.001}\n" for i in range(600)))
    got = load_recording(path, ["biceps", "TRICEPS"], fs_hz=600)
    assert got.fs_hz == 600.0 and len(got.t) == 600
    np.testing.assert_allclose(got.emg[10], [1e-5, -1e-5])


def test_text_column_is_skipped_and_datetime_time_in_parquet(tmp_path):
    path = tmp_path / "r.csv"
    path.write_text("time_s,phase,b_uv\n" + "".join(f"{i / 1000},{'rest' if i < 500 else 'lift'},{i}\n" for i in range(1000)))
    got = load_recording(path, ["b"])
    assert got.emg[999, 0] == pytest.approx(999e-6) and list(got.extra) == []
    one_line_error("column 'phase' is not numeric: 'rest' at sample 0", path, ["phase"], emg_unit="V")
    t = pd.Timestamp("2024-05-01 10:00") + pd.to_timedelta(np.arange(2000) / 2000.0, unit="s")
    pd.DataFrame({"timestamp": t, "b_v": np.zeros(2000)}).to_parquet(tmp_path / "r.parquet")
    assert load_recording(tmp_path / "r.parquet", ["b"]).fs_hz == 2000.0


def test_names_row_above_units_row(tmp_path):
    path = tmp_path / "r.csv"
    path.write_text("Time,Biceps,Force\ns,mV,N\n" + "".join(f"{i / 1000},{i},{2 * i}\n" for i in range(1000)))
    got = load_recording(path, ["Biceps"], "Force")
    assert got.emg[3, 0] == pytest.approx(3e-3) and got.force[3] == 6.0


def test_small_jitter_accepted_and_replaced_by_grid(tmp_path):
    t = 20.0 + np.round(np.arange(2000) / 1926.0, 5)  # 10 us rounding, like the kineticstoolkit file
    path = write_csv(tmp_path / "r.csv", {"Time": t, "x_v": np.zeros(2000)})
    got = load_recording(path, ["x"])
    assert got.fs_hz == pytest.approx(1926.0, rel=1e-4)
    np.testing.assert_allclose(np.diff(got.t), 1 / got.fs_hz)


def test_short_nan_runs_interpolated_with_note(tmp_path):
    x = np.arange(1000, dtype=float)
    x[[100, 101, 102, 500]] = [np.nan, np.inf, np.nan, np.nan]
    path = write_csv(tmp_path / "r.csv", {"time_s": np.arange(1000) / 1000.0, "b_mv": x})
    got = load_recording(path, ["b"])
    np.testing.assert_allclose(got.emg[:, 0], np.arange(1000.0) * 1e-3)
    assert got.notes == ["b_mv: 4 non-finite samples in 2 run(s) filled by linear interpolation"]


# ---------------------------------------------------------------- bad input


@pytest.fixture
def good_csv(tmp_path) -> Path:
    n = 1000
    return write_csv(tmp_path / "good.csv", {"time_s": np.arange(n) / 1000.0, "biceps_mv": np.zeros(n), "force_n": np.ones(n)})


def test_missing_file(tmp_path):
    one_line_error("no such recording file", tmp_path / "nope.csv", ["biceps"])


def test_unknown_format(tmp_path):
    (tmp_path / "r.mat").write_bytes(b"\0")
    one_line_error("unknown recording format '.mat'", tmp_path / "r.mat", ["biceps"])


def test_missing_column_lists_available(good_csv):
    msg = one_line_error("no column 'bicep'", good_csv, ["bicep"], "force")
    assert "biceps_mv" in msg and "force_n" in msg
    one_line_error("no column 'grip'", good_csv, ["biceps"], "grip")


def test_non_monotonic_time(tmp_path):
    t = np.arange(1000) / 1000.0
    t[500] = t[498]
    path = write_csv(tmp_path / "r.csv", {"time_s": t, "b_v": np.zeros(1000)})
    one_line_error("not strictly increasing at sample 500", path, ["b"])


def test_gap_in_time_rejected(tmp_path):
    t = np.arange(1000) / 1000.0
    t[600:] += 0.002  # two dropped samples
    path = write_csv(tmp_path / "r.csv", {"time_s": t, "b_v": np.zeros(1000)})
    one_line_error("not uniformly sampled", path, ["b"])


def test_xdf_force_stream_with_gap_rejected(tmp_path):
    t = np.arange(2000) / 1000.0
    tf = np.concatenate([t[:800], t[1500:]])  # 0.7 s missing
    write_xdf(tmp_path / "r.xdf", [
        XdfStream("Amp", "EMG", ["b"], np.zeros((2000, 1)), t, 1000.0, ["V"]),
        XdfStream("Handle", "Force", ["f"], np.zeros((len(tf), 1)), tf, 0.0, ["N"]),
    ])  # fmt: skip
    one_line_error("Handle is not uniformly sampled", tmp_path / "r.xdf", ["b"], "f")


def test_long_nan_run_names_column_and_time(tmp_path):
    x = np.zeros(1000)
    x[250:254] = np.nan
    path = write_csv(tmp_path / "r.csv", {"time_s": np.arange(1000) / 1000.0, "b_v": x})
    one_line_error(r"column 'b_v' has 4 bad samples \(non-finite or beyond ±10 V\) in a row from t=0\.2500 s", path, ["b"])


def test_many_short_nan_runs_rejected(tmp_path):
    x = np.zeros(1000)
    x[::50] = np.nan  # 20 isolated samples = 2 %
    path = write_csv(tmp_path / "r.csv", {"time_s": np.arange(1000) / 1000.0, "b_v": x})
    one_line_error("more than 1%", path, ["b"])


def test_nan_in_time(tmp_path):
    t = np.arange(1000) / 1000.0
    t[10] = np.nan
    path = write_csv(tmp_path / "r.csv", {"time_s": t, "b_v": np.zeros(1000)})
    one_line_error("not finite at sample 10", path, ["b"])


def test_too_short(good_csv):
    one_line_error(r"recording is 1\.000 s long \(1000 samples at 1000 Hz\); at least 2 s", good_csv, ["biceps"], min_duration_s=2.0)


@pytest.mark.parametrize(
    ("col", "kw", "match"),
    [
        ("biceps (furlongs)", {}, "unknown sEMG unit 'furlongs'"),
        ("biceps", {"emg_unit": "kV"}, "unknown --emg-unit 'kV'"),
        ("biceps_mv", {"emg_unit": "V"}, "labelled mv but --emg-unit V"),
        ("biceps_counts", {"emg_unit": "V"}, "labelled counts but --emg-unit V"),
        ("biceps", {}, "sEMG column 'biceps' has no unit"),
        ("biceps_deg", {}, "unknown sEMG unit 'deg'"),
        ("biceps_deg", {"emg_unit": "mV"}, "unknown sEMG unit 'deg'"),
    ],
)
def test_bad_emg_units(tmp_path, col, kw, match):
    path = write_csv(tmp_path / "r.csv", {"time_s": np.arange(1000) / 1000.0, col: np.zeros(1000)})
    one_line_error(match, path, ["biceps"], **kw)


def test_bad_force_units(tmp_path):
    cols = {"time_s": np.arange(1000) / 1000.0, "b_v": np.zeros(1000), "grip_kgf": np.ones(1000), "grip2": np.ones(1000)}
    path = write_csv(tmp_path / "r.csv", cols)
    one_line_error("unknown force unit 'kgf'", path, ["b"], "grip")
    one_line_error("unknown --force-unit 'kgf'", path, ["b"], "grip2", force_unit="kgf")
    one_line_error("force column 'grip2' has no unit", path, ["b"], "grip2")


@pytest.mark.parametrize("ext", [".csv", ".xdf"])
def test_rate_below_500_hz(tmp_path, ext):
    save_recording(make_rec(400.0), tmp_path / f"r{ext}")
    one_line_error("400 Hz is below the 500 Hz", tmp_path / f"r{ext}", ["biceps"])


def test_rate_below_500_hz_by_flag_and_time_in_ms_hint(tmp_path):
    path = write_csv(tmp_path / "r.csv", {"b_v": np.zeros(1000)})
    one_line_error("250 Hz is below", path, ["b"], fs_hz=250)
    path = write_csv(tmp_path / "s.csv", {"time": np.arange(1000.0), "b_v": np.zeros(1000)})
    one_line_error("in ms\\? name it time_ms", path, ["b"])


def test_no_time_column_and_no_fs(tmp_path):
    path = write_csv(tmp_path / "r.csv", {"b_v": np.zeros(1000)})
    one_line_error("no time column .* pass --fs", path, ["b"])


def test_given_rate_disagrees_with_time_column(good_csv):
    one_line_error("given rate 2000 Hz disagrees with the 1000 Hz", good_csv, ["biceps"], fs_hz=2000)


def test_xdf_declared_rate_disagrees_with_timestamps(tmp_path):
    t = np.arange(1000) / 900.0
    write_xdf(tmp_path / "r.xdf", [XdfStream("Amp", "EMG", ["b"], np.zeros((1000, 1)), t, 1000.0, ["V"])])
    one_line_error("declared rate 1000 Hz disagrees with the 900 Hz", tmp_path / "r.xdf", ["b"])


def test_non_numeric_column(tmp_path):
    path = tmp_path / "r.csv"
    rows = [f"{i / 1000},{i}" for i in range(1000)]
    rows[300] = "0.3,oops"
    path.write_text("time_s,b_v\n" + "\n".join(rows) + "\n")
    one_line_error(r"line 302 \('0.3,oops'\) is not numbers but has numeric rows above it", path, ["b"])
    rows = [f"{i / 1000},{i}" for i in range(20000)]  # the bad row beyond the sniffed head
    rows[15000] = "15.0,oops"
    path.write_text("time_s,b_v\n" + "\n".join(rows) + "\n")
    one_line_error("column 'b_v' is not numeric: 'oops' at sample 15000", path, ["b"])


def test_empty_and_corrupt_files(tmp_path):
    (tmp_path / "e.csv").write_text("")
    one_line_error("has no data rows", tmp_path / "e.csv", ["b"])
    (tmp_path / "h.csv").write_text("time_s,b_v\n")
    one_line_error("not a row of 2 values", tmp_path / "h.csv", ["b"])
    (tmp_path / "c.parquet").write_bytes(b"not parquet")
    one_line_error("cannot read Parquet file", tmp_path / "c.parquet", ["b"])
    (tmp_path / "c.xdf").write_bytes(b"nope")
    one_line_error("cannot read XDF file", tmp_path / "c.xdf", ["b"])


def test_ambiguous_and_repeated_columns(tmp_path):
    path = write_csv(tmp_path / "r.csv", {"time_s": np.arange(1000) / 1000.0, "b_v": np.zeros(1000), "b_mv": np.zeros(1000)})
    one_line_error("column 'b' is ambiguous", path, ["b"])
    one_line_error("asked for twice", path, ["b_v", "b_v"])


def test_save_to_unknown_format(tmp_path):
    with pytest.raises(UserInputError, match="cannot save"):
        save_recording(make_rec(1000.0), tmp_path / "r.mat")


# ---------------------------------------------------------------- real recordings

needs_shared = pytest.mark.skipif(not SHARED.is_dir(), reason="shared data (../shared) not present")


@needs_shared
@pytest.mark.parametrize(("name", "n"), [("emg.txt", 100000), ("emg_1.txt", 63880)])
def test_biosppy_counts_with_header_rate(name, n):
    rec = load_recording(SHARED / "biosppy" / name, ["EMG"], emg_unit="counts", min_duration_s=60.0)
    assert rec.fs_hz == 1000.0 and rec.emg.shape == (n, 1) and rec.emg_unit == "counts"
    assert 1500 < np.median(rec.emg) < 2600 and rec.emg.max() <= 4095  # 12-bit ADC around mid-scale


@needs_shared
def test_uci_lower_limb_mv_from_preamble():
    rec = load_recording(SHARED / "uci_lower_limb" / "5Nsen.txt", ["RF", "BF", "VM", "ST"], fs_hz=1000)
    assert rec.emg_names == ["RF", "BF", "VM", "ST"] and rec.emg.shape == (13481, 4)
    np.testing.assert_allclose(rec.emg[0], [0.0007e-3, -0.0015e-3, -0.0008e-3, 0.003e-3])
    assert rec.extra["FX (deg)"][0] == 64.1
    rec = load_recording(SHARED / "uci_lower_limb" / "3Asen.txt", ["Recto Femoral", "EMG Semitendinoso"], fs_hz=1000)
    assert rec.emg.shape == (38972, 2) and rec.duration_s == pytest.approx(38.972)
    one_line_error("no time column", SHARED / "uci_lower_limb" / "5Nsen.txt", ["RF"])


@needs_shared
def test_kineticstoolkit_volts_rate_from_time_column():
    rec = load_recording(SHARED / "kineticstoolkit" / "emg_biceps_brachii.csv", ["BicepsBrachiiR"], emg_unit="V")
    assert rec.fs_hz == pytest.approx(1925.93, abs=0.01)
    assert rec.emg.shape == (6534, 1) and rec.emg[0, 0] == -1.23e-05
    assert rec.duration_s == pytest.approx(3.39, abs=0.01)
    one_line_error("has no unit", SHARED / "kineticstoolkit" / "emg_biceps_brachii.csv", ["BicepsBrachiiR"])
