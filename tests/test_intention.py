import numpy as np
import pytest

from ewrehab.errors import UserInputError
from ewrehab.fusion.indicators import Segment, evaluate_fusion, segments_from_events
from ewrehab.fusion.intention import IntentionDetector, detect_intention


def test_sine_crossings_are_interpolated_and_signed():
    fs = 1000.0
    t = np.arange(0, 2, 1 / fs)
    _, ev = detect_intention(5 * np.sin(2 * np.pi * t), fs, threshold=2.0, bidirectional=True)
    t_on = np.arcsin(0.4) / (2 * np.pi)
    assert [e.kind for e in ev[:4]] == ["start", "stop", "start", "stop"]
    assert [e.direction for e in ev[:4]] == [1, 1, -1, -1]
    assert abs(ev[0].time_s - t_on) < 1e-4
    assert abs(ev[1].time_s - (0.5 - t_on)) < 1e-4
    assert abs(ev[2].time_s - (0.5 + t_on)) < 1e-4


def test_unidirectional_ignores_negative_force():
    _, ev = detect_intention(-5 * np.ones(100), 1000.0)
    assert ev == []


def test_hysteresis_and_minimum_duration():
    fs = 1000.0
    x = np.zeros(1000)
    x[100:105] = 3.0          # 5 ms blip: rejected by a 20 ms minimum
    x[200:600] = 3.0
    x[600:700] = 1.5          # above thr - hysteresis: still on
    _, ev = detect_intention(x, fs, threshold=2.0, hysteresis=1.0, min_duration_ms=20.0)
    assert [(e.kind, round(e.time_s, 3)) for e in ev] == [("start", 0.2), ("stop", 0.699)]
    _, ev0 = detect_intention(x, fs, threshold=2.0)
    assert len(ev0) == 4  # the blip counts, and the 1.5 N plateau ends the motion


def test_streaming_equals_batch():
    rng = np.random.default_rng(0)
    x = 4 * np.sin(np.arange(5000) / 150.0) + rng.normal(0, 0.5, 5000)
    ref_int, ref_ev = detect_intention(x, 1000.0, bidirectional=True, hysteresis=0.5, min_duration_ms=10)
    det = IntentionDetector(1000.0, bidirectional=True, hysteresis=0.5, min_duration_ms=10)
    got = np.array([det.step(v) for v in x])
    np.testing.assert_array_equal(got, ref_int)
    assert det.events == ref_ev and len(ref_ev) > 4


def test_bad_parameters():
    with pytest.raises(UserInputError):
        IntentionDetector(1000.0, threshold=0.0)
    with pytest.raises(UserInputError):
        IntentionDetector(1000.0, threshold=2.0, hysteresis=2.0)


def test_lead_and_table1_indicators():
    t = np.arange(0, 3, 0.001)
    measured = np.interp(t, [0, 1, 1.2, 1.8, 2.0, 3], [0, 0, 10, 10, 0, 0])
    ref = [Segment(1.04, 1.96, 1)]
    fused = [Segment(0.94, 1.90, 1), Segment(2.5, 2.6, 1)]
    ind = evaluate_fusion(t, measured, fused, ref)
    assert ind.cycles == 1 and ind.false_onsets == 1
    assert abs(ind.start_lead_s - 0.10) < 1e-12 and abs(ind.end_lead_s - 0.06) < 1e-12
    assert abs(ind.lead_time_s - 0.08) < 1e-12
    assert abs(ind.start_force_n - 0.0) < 1e-9 and abs(ind.end_force_n - 5.0) < 1e-9
    assert abs(ind.duration_s - 0.96) < 1e-12
    segs = segments_from_events(detect_intention(measured, 1000.0)[1], 3.0)
    assert len(segs) == 1 and abs(segs[0].start_s - 1.04) < 1e-6 and abs(segs[0].end_s - 1.96) < 1e-6
