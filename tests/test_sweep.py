"""The lead-time sweep: its scoring rules, the motion proxy and loaders, the TKEO envelope, and
`ewrehab sweep --quick` end to end."""
import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from ewrehab.cli import app
from ewrehab.fusion.indicators import Segment
from ewrehab.experiments.sweep import PREMATURE_S, Score, motion_proxy
from ewrehab.fusion.chain import PRESETS, ChainConfig, FusedChannel, IntentionChain
from ewrehab.sensing.emg_filter import filter_emg
from ewrehab.sensing.emg_force import QuadraticForceModel
from ewrehab.sensing.envelope import SlidingRms, sliding_rms

SHARED = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
needs_shared = pytest.mark.skipif(not SHARED.is_dir(), reason="shared data (../shared) not present")


def test_score_counts_false_re_and_premature_onsets_and_misses():
    ref = [Segment(1.0, 2.0, 1), Segment(4.0, 5.0, 1), Segment(7.0, 8.0, 1)]
    fused = [Segment(0.95, 1.3, 1), Segment(1.4, 2.1, 1),  # one cycle, one re-onset
             Segment(3.0, 3.2, 1),  # in rest: false
             Segment(3.5, 4.8, 1)]  # 0.5 s early: premature
    s = Score()
    s.add(fused, ref)
    r = s.row()
    assert (r["cycles"], r["missed"], r["false_onsets"], r["re_onsets"], r["premature_onsets"]) == (2, 1, 1, 1, 1)
    assert r["start_lead_ms"] == pytest.approx(1e3 * (0.05 + 0.5) / 2)
    assert r["end_lead_ms"] == pytest.approx(1e3 * (-0.1 + 0.2) / 2)
    assert PREMATURE_S == 0.4


def test_motion_proxy_is_zero_at_rest_and_rises_out_of_it():
    fs = 1000.0
    t = np.arange(4000) / fs
    flex = np.deg2rad(np.where((t > 1) & (t < 3), 80 - 60 * np.sin(np.pi * (t - 1) / 2), 80))  # knee extends
    p = motion_proxy(flex, fs, "knee")
    assert np.all(p[t < 0.9] < 0.1) and p.max() > 10 and np.all(p >= 0)
    elbow = np.deg2rad(np.where((t > 1) & (t < 3), 30 + 90 * np.sin(np.pi * (t - 1) / 2), 30))
    assert motion_proxy(elbow, fs, "elbow")[2000] > 5 and motion_proxy(elbow, fs, "elbow")[500] < 0.1


def test_tkeo_envelope_streams_as_it_batches_and_the_chain_runs_it():
    rng = np.random.default_rng(0)
    x = rng.normal(0, 1e-4, (3000, 1)) * (1 + 5 * (np.arange(3000) > 1500))[:, None]
    s = SlidingRms(1000.0, 1, 50.0, "tkeo")
    stream = np.vstack([s.step(r) for r in x[:700]] + [s.process_block(x[700:])])
    np.testing.assert_array_equal(stream, sliding_rms(x, 1000.0, 50.0, "tkeo"))
    cfg = ChainConfig(envelope="tkeo", rms_window_ms=50.0)
    force = np.where(np.arange(3000) > 1550, 6.0, 0.0)
    model = QuadraticForceModel().fit(cfg.emg_rms(x)[:, 0], force)
    out = IntentionChain(cfg, [FusedChannel("e", [(0, model)])]).process_block(x, f_measured=force)
    np.testing.assert_array_equal(out.rms, sliding_rms(filter_emg(x, 1000.0, notch_hz=50.0), 1000.0, 50.0, "tkeo"))
    with pytest.raises(Exception):
        ChainConfig(envelope="hilbert")


def test_the_paper_preset_keeps_the_papers_settings():
    cfg = ChainConfig.preset("paper")
    assert (cfg.envelope, cfg.rms_window_ms, cfg.fusion_period_ms, cfg.gain) == ("rms", 100.0, 50.0, 0.4)
    assert PRESETS["paper"]["gain"] == 0.4


@needs_shared
def test_motion_loaders_read_the_real_recordings():
    from ewrehab.io.motion import load_c3d_elbow, load_uci_lower_limb

    u = load_uci_lower_limb(SHARED / "uci_lower_limb" / "5Nsen.txt")
    assert u.emg.shape == (13480, 4) and u.fs_hz == 1000.0 and np.max(np.abs(u.emg)) < 0.01  # mV -> V
    assert 60 < np.rad2deg(u.angle_rad).max() < 75
    c = load_c3d_elbow(SHARED / "pyomeca" / "markers_analogs.c3d", ("Biceps.EMG4",))
    assert c.fs_hz == 2000.0 and c.emg.shape == (11600, 1)
    deg = np.rad2deg(c.angle_rad)
    assert 20 < deg.min() < 40 and 120 < deg.max() < 160


def test_sweep_quick_end_to_end(tmp_path):
    args = ["sweep", "--quick", "--out", str(tmp_path / "sw"), "--json"]
    if SHARED.is_dir():
        args += ["--data", str(SHARED)]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    res = json.loads(r.output)
    assert len(res["rows"]) == 4 and res["chosen"] in res["rows"] and res["paper"]["rms_window_ms"] == 100.0
    virtual = res["datasets"][0]
    assert res["paper"][virtual]["cycles"] == 4 and res["paper"][virtual]["start_lead_ms"] > 5
    if SHARED.is_dir():
        assert len(res["datasets"]) == 4
    assert "paper)" in (tmp_path / "sw" / "sweep.md").read_text()
    r = CliRunner().invoke(app, ["sweep", "--quick", "--data", str(tmp_path / "nowhere")])
    assert r.exit_code == 2
