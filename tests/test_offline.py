"""calibrate and fuse as a careless user runs them: outputs that would destroy inputs, Ctrl-C,
glitch cells, absurd options, truncated files; several channels; streaming equals batch."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from ewrehab.cli import app
from ewrehab.errors import UserInputError
from ewrehab.io.atomic import staged_dir, write_json
from ewrehab.io.xdf_write import XdfStream, write_xdf
from ewrehab.offline import Calibration, calibrate, fuse
from ewrehab.subject.virtual import VirtualSubject

runner = CliRunner()


@pytest.fixture(scope="module")
def rec(tmp_path_factory):
    d = tmp_path_factory.mktemp("rec")
    frame = VirtualSubject(seed=5).simulate(n_cycles=12).to_frame()[["time_s", "biceps_v", "force_n"]]
    frame.to_csv(d / "rec.csv", index=False)
    r = runner.invoke(app, ["calibrate", str(d / "rec.csv"), "--emg", "biceps_v", "--force", "force_n",
                            "--out", str(d / "model.json")])
    assert r.exit_code == 0, r.output
    return d, frame


def one_line_exit_2(r, *needles: str) -> str:
    assert r.exit_code == 2, r.output
    msg = r.stderr
    assert len(msg.strip().splitlines()) == 1 and "Traceback" not in msg, msg
    for n in needles:
        assert n in msg, msg
    return msg


# ---------------------------------------------------------------- never destroy an input


def _snapshot(*paths: Path) -> list[bytes]:
    return [p.read_bytes() for p in paths]


@pytest.mark.parametrize("target", ["rec", "model", "events", "symlink", "model_symlink"])
def test_fuse_refuses_outputs_that_are_inputs(rec, tmp_path, target):
    d, _ = rec
    src, model = tmp_path / "rec.csv", tmp_path / "model.json"
    src.write_bytes((d / "rec.csv").read_bytes())
    model.write_bytes((d / "model.json").read_bytes())
    before = _snapshot(src, model)
    if target == "rec":
        out = src
    elif target == "model":
        out = model
    elif target == "events":  # <out>_events.csv would be the recording
        src.rename(tmp_path / "x_events.csv")
        src = tmp_path / "x_events.csv"
        out = tmp_path / "x.csv"
    elif target == "symlink":
        out = tmp_path / "link.csv"
        out.symlink_to(src)
    else:
        out = tmp_path / "link.csv"
        out.symlink_to(model)
    r = runner.invoke(app, ["fuse", str(src), "--model", str(model), "--force", "force_n", "--out", str(out)])
    one_line_exit_2(r, "refusing to overwrite")
    assert _snapshot(src, model) == before


def test_calibrate_refuses_to_overwrite_the_recording(rec, tmp_path):
    d, _ = rec
    src = tmp_path / "rec.csv"
    src.write_bytes((d / "rec.csv").read_bytes())
    before = src.read_bytes()
    r = runner.invoke(app, ["calibrate", str(src), "--emg", "biceps_v", "--force", "force_n", "--out", str(src)])
    one_line_exit_2(r, "refusing to overwrite")
    assert src.read_bytes() == before


def test_failed_second_output_leaves_no_first(rec, tmp_path):
    d, _ = rec
    (tmp_path / "fused_events.csv").mkdir()  # the events file cannot be written
    r = runner.invoke(app, ["fuse", str(d / "rec.csv"), "--model", str(d / "model.json"), "--out", str(tmp_path / "fused.csv")])
    one_line_exit_2(r)
    assert not (tmp_path / "fused.csv").exists() and not any(p.name.startswith(".") for p in tmp_path.iterdir())


def test_staged_report_is_all_or_nothing(tmp_path):
    out = tmp_path / "report"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    with pytest.raises(KeyboardInterrupt):
        with staged_dir(out) as stage:
            (stage / "fusion").mkdir()
            (stage / "fusion" / "index.html").write_text("complete-looking")
            raise KeyboardInterrupt
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["keep.txt", "report"]
    with staged_dir(out) as stage:
        (stage / "fusion").mkdir()
        (stage / "fusion" / "index.html").write_text("done")
    assert (out / "fusion" / "index.html").read_text() == "done" and (out / "keep.txt").exists()


def test_model_json_is_never_non_finite(tmp_path):
    with pytest.raises(UserInputError, match="non-finite"):
        write_json(tmp_path / "m.json", {"coef": [float("nan"), 1.0, 2.0]})
    assert list(tmp_path.iterdir()) == []


def test_ctrl_c_during_fuse_writes_nothing(rec, tmp_path):
    """SIGINT while fuse runs over a long file: one line, exit 130, no fused.csv, no temporaries."""
    d, frame = rec
    big = tmp_path / "long.csv"  # 100 x the recording without a time column (--fs-hz): 33 minutes
    body = frame[["biceps_v", "force_n"]].to_csv(index=False, header=False)
    with open(big, "w") as fh:
        fh.write("biceps_v,force_n\n" + body * 100)
    exe = Path(sys.executable).parent / "ewrehab"
    out = tmp_path / "out" / "fused.csv"
    out.parent.mkdir()
    p = subprocess.Popen([str(exe), "fuse", str(big), "--model", str(d / "model.json"), "--fs-hz", "1000", "--out", str(out)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while not list(out.parent.iterdir()) and time.time() < deadline and p.poll() is None:
        time.sleep(0.05)  # wait until it is writing its temporary file
    assert p.poll() is None, "fuse ended before it could be interrupted"
    time.sleep(0.2)
    p.send_signal(signal.SIGINT)
    _, stderr = p.communicate(timeout=60)
    assert p.returncode == 130
    assert stderr.strip().splitlines() == ["interrupted; nothing written"]
    assert list(out.parent.iterdir()) == []


# ---------------------------------------------------------------- glitch cells


def _with_glitches(frame, col: str, idx, value: float) -> pd.DataFrame:
    g = frame.copy()
    g.loc[list(idx), col] = value
    return g


@pytest.mark.parametrize("col", ["force_n", "biceps_v"])
def test_three_impossible_cells_are_repaired_and_reported(rec, tmp_path, col):
    d, frame = rec
    p = tmp_path / "glitch.csv"
    _with_glitches(frame, col, [4000, 9000, 15000], 1e300).to_csv(p, index=False)
    model = tmp_path / "m.json"
    r = runner.invoke(app, ["calibrate", str(p), "--emg", "biceps_v", "--force", "force_n", "--out", str(model)])
    assert r.exit_code == 0, r.output
    assert "3 bad samples (3 beyond" in r.stdout  # the repair is said in the text output
    good = json.loads((d / "model.json").read_text())
    got = json.loads(model.read_text())  # strict JSON: json would fail on NaN/Infinity only if asked; check values
    assert all(np.isfinite(got["coef"])) and got["n_samples"] == good["n_samples"]
    np.testing.assert_allclose(got["coef"], good["coef"], rtol=0.05)
    r = runner.invoke(app, ["fuse", str(p), "--model", str(model), "--out", str(tmp_path / "f.csv"), "--json"])
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout)
    assert s["cycles"] == 12 and s["false_onsets"] == 0 and any("beyond" in n for n in s["notes"])
    out = pd.read_csv(tmp_path / "f.csv")
    assert out["emg_force_n"].iloc[16000:].max() > 1.0  # the sEMG estimate lives on after the glitch


def test_too_many_impossible_cells_are_rejected(rec, tmp_path):
    _, frame = rec
    p = tmp_path / "glitch.csv"
    _with_glitches(frame, "force_n", range(0, len(frame), 50), 1e300).to_csv(p, index=False)
    r = runner.invoke(app, ["calibrate", str(p), "--emg", "biceps_v", "--force", "force_n", "--out", str(tmp_path / "m.json")])
    one_line_exit_2(r, "force_n", "more than 1%")
    assert not (tmp_path / "m.json").exists()


# ---------------------------------------------------------------- XDF


def _xdf(tmp_path, frame) -> Path:
    ts = 1000.0 + frame["time_s"].to_numpy()
    p = tmp_path / "s.xdf"
    write_xdf(p, [XdfStream("sEMG", "EMG", ["biceps"], frame[["biceps_v"]].to_numpy(), ts, 1000.0, ["V"]),
                  XdfStream("Handle", "Force", ["force"], frame[["force_n"]].to_numpy(), ts, 1000.0, ["N"])])
    return p


def test_truncated_xdf_is_reported_and_pyxdf_stays_quiet(rec, tmp_path, capfd):
    _, frame = rec
    p = _xdf(tmp_path, frame)
    cut = tmp_path / "cut.xdf"
    cut.write_bytes(p.read_bytes()[: int(p.stat().st_size * 0.7)])
    r = runner.invoke(app, ["calibrate", str(cut), "--emg", "biceps", "--force", "force", "--out",
                            str(tmp_path / "m.json"), "--json"])
    assert r.exit_code == 0, r.output
    notes = json.loads(r.stdout)["notes"]
    assert any("truncated: stream sEMG ends without its footer after" in n and "lost" in n for n in notes), notes
    garbage = tmp_path / "garbage.xdf"
    garbage.write_bytes(b"XDF:" + bytes(range(256)) * 4)
    r = runner.invoke(app, ["calibrate", str(garbage), "--emg", "biceps", "--force", "force", "--out", str(tmp_path / "m2.json")])
    one_line_exit_2(r)
    assert capfd.readouterr().err == ""  # nothing from pyxdf's own logger reached the terminal


# ---------------------------------------------------------------- options


@pytest.mark.parametrize("args,needles", [
    (["--min-duration-ms", "1e300"], ["--min-duration-ms 1e+300"]),
    (["--gain", "1.5"], ["--gain 1.5"]),
    (["--threshold-n", "-1"], ["--threshold-n -1"]),
    (["--hysteresis-n", "5"], ["--hysteresis-n 5"]),
    (["--fusion-period-ms", "0"], ["--fusion-period-ms 0"]),
])
def test_fuse_options_checked_with_the_flag_and_the_value(rec, tmp_path, args, needles):
    d, _ = rec
    r = runner.invoke(app, ["fuse", str(d / "rec.csv"), "--model", str(d / "model.json"), "--out", str(tmp_path / "f.csv"), *args])
    msg = one_line_exit_2(r, *needles)
    assert "ChainConfig" not in msg and "(" not in msg.split(":")[0]


@pytest.mark.parametrize("value", ["30000", "1e12", "nan"])
def test_rms_window_longer_than_the_recording_or_absurd(rec, tmp_path, value):
    d, _ = rec
    r = runner.invoke(app, ["calibrate", str(d / "rec.csv"), "--emg", "biceps_v", "--force", "force_n",
                            "--rms-window-ms", value, "--out", str(tmp_path / "m.json")])
    one_line_exit_2(r, "--rms-window-ms")


def test_threshold_below_the_noise_floor_warns(rec, tmp_path):
    d, _ = rec
    r = runner.invoke(app, ["fuse", str(d / "rec.csv"), "--model", str(d / "model.json"), "--threshold-n", "0.001",
                            "--out", str(tmp_path / "f.csv")])
    assert r.exit_code == 0, r.output
    assert "warning: --threshold-n 0.001 N is below the noise floor" in r.stderr


def test_unit_flag_named_in_errors(rec, tmp_path):
    d, _ = rec
    r = runner.invoke(app, ["calibrate", str(d / "rec.csv"), "--emg", "biceps_v", "--force", "force_n",
                            "--force-unit", "lbf", "--out", str(tmp_path / "m.json")])
    msg = one_line_exit_2(r, "--force-unit 'lbf'")
    assert "force_unit" not in msg


# ---------------------------------------------------------------- segments, mains, channels


def test_from_to_segments_select_the_calibration_trials(rec, tmp_path):
    d, frame = rec
    cal_all = calibrate(d / "rec.csv", "biceps_v", "force_n")
    cal_win = calibrate(d / "rec.csv", "biceps_v", "force_n", from_s=[2.0, 12.0], to_s=[8.0, 16.0])
    assert cal_win.models[0].n_samples_ == 6001 + 4001 < cal_all.models[0].n_samples_
    assert cal_win.to_dict()["segments_s"] == [[2.0, 8.0], [12.0, 16.0]]
    r = runner.invoke(app, ["calibrate", str(d / "rec.csv"), "--emg", "biceps_v", "--force", "force_n",
                            "--from", "30", "--to", "20", "--out", str(tmp_path / "m.json")])
    one_line_exit_2(r, "--to 20")


def test_mains_detected_and_reported_at_the_default(rec, tmp_path):
    d, frame = rec
    p = tmp_path / "hum.csv"
    hum = frame.assign(biceps_v=frame.biceps_v + 2e-4 * np.sin(2 * np.pi * 60.0 * frame.time_s))
    hum.to_csv(p, index=False)
    r = runner.invoke(app, ["calibrate", str(p), "--emg", "biceps_v", "--force", "force_n", "--out", str(tmp_path / "m.json")])
    assert r.exit_code == 0, r.output
    assert "mains 60 Hz detected" in r.stdout and json.loads((tmp_path / "m.json").read_text())["notch_hz"] == 60.0
    cal = calibrate(d / "rec.csv", "biceps_v", "force_n", notch_hz=0)
    assert cal.notch_hz is None and not any("mains" in n for n in cal.notes)


def _three_muscles(path: Path, seconds: float = 40.0, fs: float = 1000.0) -> None:
    """Biceps drives the elbow force; supinator (+) and pronator teres (-) drive one signed
    radioulnar force; each force follows its muscle's activation after a 60 ms delay."""
    rng = np.random.default_rng(7)
    n = int(seconds * fs)
    t = np.arange(n) / fs
    def pulses(offset):
        ph = (t - offset) % 4.0
        return np.where((ph > 0.5) & (ph < 1.7), np.sin(np.pi * (ph - 0.5) / 1.2) ** 2, 0.0) * (t > 2.0)
    a_b, a_s, a_p = pulses(0.0), pulses(1.3), pulses(2.6)
    delay = int(0.06 * fs)
    lag = lambda a: np.concatenate([np.zeros(delay), a[:-delay]])
    emg = [rng.normal(size=n) * (2e-6 + 1e-4 * a) for a in (a_b, a_s, a_p)]
    elbow = 25 * lag(a_b) + rng.normal(0, 0.05, n)
    ru = 12 * lag(a_s) - 12 * lag(a_p) + rng.normal(0, 0.05, n)
    pd.DataFrame({"time_s": t, "biceps_v": emg[0], "supinator_v": emg[1], "pronator_v": emg[2],
                  "elbow_n": elbow, "radioulnar_n": ru}).to_csv(path, index=False)


def test_three_channels_one_model_each_with_signed_radioulnar(tmp_path):
    p = tmp_path / "three.csv"
    _three_muscles(p)
    model = tmp_path / "m.json"
    r = runner.invoke(app, ["calibrate", str(p), "--emg", "biceps", "--emg", "supinator", "--emg", "pronator",
                            "--force", "elbow_n", "--force", "radioulnar_n", "--force", "radioulnar_n",
                            "--direction", "1", "--direction", "1", "--direction", "-1", "--out", str(model)])
    assert r.exit_code == 0, r.output
    d = json.loads(model.read_text())
    assert [m["muscle"] for m in d["models"]] == ["biceps", "supinator", "pronator"]
    assert [m["direction"] for m in d["models"]] == [1, 1, -1] and all(m["r2"] > 0.5 for m in d["models"])
    r = runner.invoke(app, ["fuse", str(p), "--model", str(model), "--out", str(tmp_path / "f.csv"), "--json"])
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout)
    elbow, ru = s["channels"]
    assert elbow["channel"] == "elbow" and ru["channel"] == "radioulnar"
    assert elbow["cycles"] == 9 and ru["cycles"] == 20  # supinations (+) and pronations (-) alternate
    # the sEMG leads on both channels; how much depends on the chain's design (the sweep's default
    # leads this synthetic file by about 5 ms at the elbow, the paper preset by more)
    assert elbow["start_lead_ms"] > 0 and ru["start_lead_ms"] > 0
    out = pd.read_csv(tmp_path / "f.csv")
    assert {"elbow_fused_n", "radioulnar_fused_n", "radioulnar_intent"} <= set(out.columns)
    assert out["radioulnar_intent"].min() == -1 and out["radioulnar_intent"].max() == 1
    ev = pd.read_csv(tmp_path / "f_events.csv")
    assert set(ev["channel"]) == {"elbow", "radioulnar"}


# ---------------------------------------------------------------- streaming = batch


def test_fuse_in_small_blocks_equals_one_block(rec, tmp_path):
    d, _ = rec
    a = fuse(d / "rec.csv", d / "model.json", tmp_path / "a.csv", block_samples=777, keep_samples=True)
    b = fuse(d / "rec.csv", d / "model.json", tmp_path / "b.csv", block_samples=10**9, keep_samples=True)
    pd.testing.assert_frame_equal(a.samples, b.samples)
    assert (tmp_path / "a.csv").read_bytes() == (tmp_path / "b.csv").read_bytes()
    assert a.summary() | {"out": None, "events": None} == b.summary() | {"out": None, "events": None}
    assert a.channels[0].indicators.cycles == 12


def test_fuse_matches_the_whole_recording_chain(rec):
    """The streamed indicators equal those computed on the whole arrays, as fuse did before."""
    from ewrehab.fusion.indicators import evaluate_fusion, segments_from_events
    from ewrehab.fusion.intention import detect_intention
    from ewrehab.io.recordings import load_recording

    d, _ = rec
    res = fuse(d / "rec.csv", d / "model.json", keep_samples=True)
    r = load_recording(d / "rec.csv", ["biceps_v"], "force_n")
    s = res.samples
    fused_events = segments_from_events(
        detect_intention(s["fused_n"].to_numpy(), r.fs_hz, threshold=2.0, min_duration_ms=20.0)[1], r.t[-1])
    force_only = segments_from_events(detect_intention(r.force, r.fs_hz, threshold=2.0, min_duration_ms=20.0)[1], r.t[-1])
    ind = evaluate_fusion(r.t, r.force, fused_events, force_only)
    got = res.channels[0].indicators
    assert got.cycles == ind.cycles and got.start_force_n == pytest.approx(ind.start_force_n, abs=1e-12)
    assert got.lead_time_s == pytest.approx(ind.lead_time_s, abs=1e-12)


def test_calibration_round_trips_through_its_file(rec, tmp_path):
    d, _ = rec
    cal = Calibration.load(d / "model.json")
    assert cal.force_columns == ["force_n"] and cal.rms_window_ms == 100.0
    cal.save(tmp_path / "again.json")
    assert Calibration.load(tmp_path / "again.json").to_dict() == cal.to_dict()


def test_old_one_model_files_still_fuse(rec, tmp_path):
    d, _ = rec
    old = tmp_path / "old.json"
    m = json.loads((d / "model.json").read_text())
    del m["force_column"]
    old.write_text(json.dumps(m))
    res = fuse(d / "rec.csv", old, force="force_n")
    assert res.channels[0].indicators.cycles == 12
    assert os.path.exists(old)
