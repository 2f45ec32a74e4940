"""Recordings as labs export them, made by the tests in each exporter's shape, through
`ewrehab calibrate` and `ewrehab fuse` without editing; and the real recordings in ../shared."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from ewrehab.cli import app
from ewrehab.io.recordings import load_recording
from ewrehab.subject.virtual import VirtualSubject

runner = CliRunner()
SHARED = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
needs_shared = pytest.mark.skipif(not SHARED.is_dir(), reason="shared data (../shared) not present")


@pytest.fixture(scope="module")
def frame():
    return VirtualSubject(seed=5).simulate(n_cycles=12).to_frame()[["time_s", "biceps_v", "force_n"]]


def _through_cli(path: Path, tmp: Path, emg: str, force: str, *extra: str, cycles: int = 12) -> dict:
    model = tmp / "model.json"
    r = runner.invoke(app, ["calibrate", str(path), "--emg", emg, "--force", force, "--out", str(model), "--json", *extra])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["r2"] > 0.8
    r = runner.invoke(app, ["fuse", str(path), "--model", str(model), "--out", str(tmp / "fused.csv"), "--json", *extra])
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout)
    assert s["cycles"] == cycles and s["start_lead_ms"] > 5.0
    return s


def test_quoted_header_with_commas_uv(frame, tmp_path):
    """Noraxon/Delsys-style names: '"RT BICEPS BR., uV"' (a comma inside quotes, unit after it)."""
    p = tmp_path / "noraxon.csv"
    df = pd.DataFrame({"time": frame.time_s, "RT BICEPS BR., uV": frame.biceps_v * 1e6, "Load, N": frame.force_n})
    df.to_csv(p, index=False, quoting=1)
    rec = load_recording(p, ["RT BICEPS BR."], "Load")
    np.testing.assert_allclose(rec.emg[:, 0], frame.biceps_v, rtol=1e-12)
    _through_cli(p, tmp_path, "RT BICEPS BR.", "Load")


def test_semicolon_decimal_comma_with_bom(frame, tmp_path):
    """A European spreadsheet: UTF-8 BOM, ';' separators, ',' decimals, 'Time (s)'."""
    p = tmp_path / "excel.csv"
    df = pd.DataFrame({"Time (s)": frame.time_s, "Biceps (mV)": frame.biceps_v * 1e3, "Force (N)": frame.force_n})
    p.write_bytes(b"\xef\xbb\xbf" + df.to_csv(index=False, sep=";", decimal=",").encode())
    rec = load_recording(p, ["Biceps"], "Force")
    assert rec.fs_hz == 1000.0
    np.testing.assert_allclose(rec.force, frame.force_n, rtol=1e-12)
    _through_cli(p, tmp_path, "Biceps", "Force")


def test_delsys_x_s_time_columns(frame, tmp_path):
    """Delsys Trigno: an 'X[s]' time column before every channel."""
    p = tmp_path / "delsys.csv"
    df = pd.DataFrame({"X[s]": frame.time_s, "Biceps: EMG 1 [V]": frame.biceps_v, "X[s].1": frame.time_s,
                       "Load [N]": frame.force_n})
    df.columns = ["X[s]", "Biceps: EMG 1 [V]", "X[s]", "Load [N]"]
    df.to_csv(p, index=False)
    assert load_recording(p, ["Biceps: EMG 1"], "Load").fs_hz == 1000.0
    _through_cli(p, tmp_path, "Biceps: EMG 1", "Load")


def test_openbci_header_rate_comments_and_no_time(frame, tmp_path):
    """OpenBCI GUI: '%' header lines with 'Sample Rate = 1000 Hz', a jittery Unix 'Timestamp'."""
    rng = np.random.default_rng(0)
    p = tmp_path / "OpenBCI-RAW.txt"
    unix = 1.7e9 + frame.time_s + rng.uniform(0, 0.004, len(frame))  # USB-batch jitter, 4 periods
    body = pd.DataFrame({"Sample Index": np.arange(len(frame)) % 256, "EXG Channel 0": frame.biceps_v * 1e6,
                         "Force": frame.force_n, "Timestamp": unix})
    p.write_text("%OpenBCI Raw EXG Data\n%Number of channels = 2\n%Sample Rate = 1000 Hz\n%Board = Cyton\n"
                 + body.to_csv(index=False, float_format="%.6f"))
    r = runner.invoke(app, ["calibrate", str(p), "--emg", "EXG Channel 0", "--force", "Force", "--emg-unit", "uV",
                            "--force-unit", "N", "--out", str(tmp_path / "m.json")])
    assert r.exit_code == 2 and "--no-time" in r.stderr  # the jittery clock is refused, naming the way out
    rec = load_recording(p, ["EXG Channel 0"], "Force", emg_unit="uV", force_unit="N", no_time=True)
    assert rec.fs_hz == 1000.0 and len(rec.t) == len(frame)
    _through_cli(p, tmp_path, "EXG Channel 0", "Force", "--emg-unit", "uV", "--force-unit", "N", "--no-time")


def test_time_col_flag_and_no_time_with_fs(frame, tmp_path):
    p = tmp_path / "r.tsv"
    pd.DataFrame({"elapsed_ms": frame.time_s * 1e3, "biceps_v": frame.biceps_v, "force_n": frame.force_n}).to_csv(
        p, index=False, sep="\t")
    r = runner.invoke(app, ["calibrate", str(p), "--emg", "biceps_v", "--force", "force_n", "--out", str(tmp_path / "m.json")])
    assert r.exit_code == 2 and "--fs-hz" in r.stderr and "--time-col" in r.stderr
    assert load_recording(p, ["biceps"], "force", time_col="elapsed_ms").fs_hz == 1000.0
    _through_cli(p, tmp_path, "biceps_v", "force_n", "--time-col", "elapsed_ms")
    _through_cli(p, tmp_path, "biceps_v", "force_n", "--no-time", "--fs-hz", "1000")


def test_row_wider_than_64_kib(frame, tmp_path):
    """A 64-channel amplifier export with long names and many auxiliary columns: every row is
    wider than 64 KiB."""
    p = tmp_path / "wide.csv"
    sub = frame.iloc[:1000]
    aux = np.random.default_rng(1).normal(size=4000)
    head = ",".join(["time_s", "biceps_v", "force_n"] + [f"aux_channel_with_a_long_name_{j:04d}_v" for j in range(4000)])
    tail = "," + ",".join(f"{v:.12e}" for v in aux)
    rows = [f"{t!r},{e!r},{f!r}{tail}" for t, e, f in sub.itertuples(index=False)]
    p.write_text(head + "\n" + "\n".join(rows) + "\n")
    assert len(rows[0]) > 65536
    rec = load_recording(p, ["biceps"], "force")
    np.testing.assert_array_equal(rec.emg[:, 0], sub.biceps_v)
    assert len(rec.extra) == 4000 and rec.extra["aux_channel_with_a_long_name_0007_v"][5] == float(f"{aux[7]:.12e}")


def test_c3d_analog_channels(frame, tmp_path):
    """A C3D file (motion-capture labs) with the sEMG and a load cell as analog channels."""
    ezc3d = pytest.importorskip("ezc3d")
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [100.0]
    c["parameters"]["POINT"]["LABELS"]["value"] = ("m1",)
    c["parameters"]["ANALOG"]["RATE"]["value"] = [1000.0]
    c["parameters"]["ANALOG"]["LABELS"]["value"] = ("Biceps.EMG1", "Force.Fz1")
    c["parameters"]["ANALOG"]["UNITS"]["value"] = ("V", "N")
    n = len(frame) // 10 * 10
    c["data"]["points"] = np.ones((4, 1, n // 10))
    c["data"]["analogs"] = np.stack([frame.biceps_v.to_numpy()[:n], frame.force_n.to_numpy()[:n]])[None]
    p = tmp_path / "trial.c3d"
    c.write(str(p))
    rec = load_recording(p, ["Biceps.EMG1"], "Force.Fz1")
    assert rec.fs_hz == 1000.0
    np.testing.assert_allclose(rec.emg[:, 0], frame.biceps_v.to_numpy()[:n], rtol=1e-6, atol=1e-12)
    _through_cli(p, tmp_path, "Biceps.EMG1", "Force.Fz1")


# ---------------------------------------------------------------- real recordings


@needs_shared
def test_real_c3d_pyomeca():
    pytest.importorskip("ezc3d")
    rec = load_recording(SHARED / "pyomeca" / "markers_analogs.c3d", ["Biceps.EMG4", "Triceps.EMG5"])
    assert rec.fs_hz == 2000.0 and rec.emg.shape == (11600, 2) and rec.duration_s == pytest.approx(5.8)
    assert 1e-6 < np.std(rec.emg[:, 0]) < 1e-2  # volts at the amplifier


@needs_shared
def test_real_kineticstoolkit_emg_with_a_made_force_through_the_cli(tmp_path):
    """The real biceps sEMG (1926 Hz, V) with a force column made from its own envelope, delayed
    by 60 ms as an electromechanical delay, in the file's own layout: calibrate then fuse."""
    src = pd.read_csv(SHARED / "kineticstoolkit" / "emg_biceps_brachii.csv")
    emg = src["BicepsBrachiiR"].to_numpy()
    fs = 1 / np.median(np.diff(src["Time"]))
    env = pd.Series(np.abs(emg - emg.mean())).rolling(int(0.1 * fs), min_periods=1).mean().to_numpy()
    d = int(0.06 * fs)
    force = np.concatenate([np.full(d, env[0]), env[:-d]]) / env.max() * 30.0
    p = tmp_path / "biceps_with_force.csv"
    pd.DataFrame({"Time": src["Time"], "BicepsBrachiiR": emg, "Force": force}).to_csv(p, index=False)
    model = tmp_path / "m.json"
    r = runner.invoke(app, ["calibrate", str(p), "--emg", "BicepsBrachiiR", "--force", "Force", "--emg-unit", "V",
                            "--force-unit", "N", "--out", str(model), "--json"])
    assert r.exit_code == 0, r.output
    assert any("mains" in n for n in json.loads(r.stdout)["notes"])
    r = runner.invoke(app, ["fuse", str(p), "--model", str(model), "--emg-unit", "V", "--force-unit", "N",
                            "--threshold-n", "5", "--out", str(tmp_path / "f.csv"), "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["fs_hz"] == pytest.approx(1925.93, abs=0.01)


@needs_shared
def test_real_uci_mains_detection_is_reported():
    from ewrehab.sensing.mains import detect_mains

    rec = load_recording(SHARED / "uci_lower_limb" / "5Nsen.txt", ["RF", "BF", "VM", "ST"], fs_hz=1000)
    est = detect_mains(rec.emg, rec.fs_hz)
    assert set(est.ratio) == {50.0, 60.0} and all(np.isfinite(v) for v in est.ratio.values())
    assert "mains" in est.describe()


def test_corrupt_c3d_is_one_line(tmp_path):
    pytest.importorskip("ezc3d")
    p = tmp_path / "bad.c3d"
    p.write_bytes(b"\x02P" + bytes(500))
    r = runner.invoke(app, ["calibrate", str(p), "--emg", "a", "--force", "b", "--out", str(tmp_path / "m.json")])
    assert r.exit_code == 2 and len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.output
