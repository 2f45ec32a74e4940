"""LSL backends against real pylsl outlets in this process (run inside loopback-only)."""

import sys
import threading
import time
from pathlib import Path

import numpy as np
import pylsl
import pytest

from ewrehab.errors import DeviceError
from ewrehab.hardware.lsl import LSLEMGSource, LSLForceSensor, LSLStreamConfig

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from runtime_helpers import host_timing  # noqa: E402

pytestmark = host_timing


def _outlet(name, n_ch, rate, labels=None, units=None, type_="EMG", fmt=pylsl.cf_float32):
    info = pylsl.StreamInfo(name, type_, n_ch, rate, fmt, f"{name}-src")
    if labels:
        info.set_channel_labels(labels)
    if units:
        info.set_channel_units(units)
    return pylsl.StreamOutlet(info)


def _read_until(src, n, timeout=10.0):
    parts, t_end = [], time.monotonic() + timeout
    while sum(len(p[1]) for p in parts) < n and time.monotonic() < t_end:
        parts.append(src.read())
        time.sleep(0.002)
    return [np.concatenate([p[i] for p in parts]) for i in range(3)]


def _push_counter(outlet, n, rate, n_ch, block=20, start=0, t0=None):
    """Push samples whose every channel holds the sample index, in real time."""
    t0 = pylsl.local_clock() if t0 is None else t0
    for i in range(start, start + n, block):
        k = min(block, start + n - i)
        x = np.repeat(np.arange(i, i + k, dtype=np.float64)[:, None], n_ch, axis=1)
        t_last = t0 + (i + k - 1) / rate
        while pylsl.local_clock() < t_last:
            time.sleep(0.0005)
        outlet.push_chunk(x, t_last)
    return t0


def test_clock_is_the_loop_clock():
    assert abs(pylsl.local_clock() - time.monotonic()) < 1e-3


def test_missing_stream_names_what_was_found():
    o = _outlet("other-amp", 2, 1000)  # noqa: F841  (kept alive while resolving)
    with pytest.raises(DeviceError, match=r"no LSL stream named 'missing'.*found: 'other-amp' \(EMG, 2 ch, 1000 Hz\)"):
        LSLEMGSource(LSLStreamConfig(name="missing", resolve_timeout_s=0.5)).start()
    with pytest.raises(DeviceError, match=r"named 'other-amp' of type 'Force'"):
        LSLEMGSource(LSLStreamConfig(name="other-amp", type="Force", resolve_timeout_s=0.5)).start()


def test_every_sample_arrives_once_in_order_mapped_by_label_and_unit():
    rate, n = 2000.0, 3000
    o = _outlet("amp-labels", 2, rate, labels=["supinator", "Biceps brachii"], units=["mV", "mV"], fmt=pylsl.cf_double64)
    src = LSLEMGSource(LSLStreamConfig(name="amp-labels", type="EMG"))
    src.start()
    assert src.present == ("biceps", "supinator")
    th = threading.Thread(target=_push_counter, args=(o, n, rate, 2))
    th.start()
    x, t_stream, t_loop = _read_until(src, n)
    th.join()
    src.stop()
    assert len(x) == n == src.received
    np.testing.assert_array_equal(x[:, 0], np.arange(n) * 1e-3)  # biceps from column 1, mV -> V
    np.testing.assert_array_equal(x[:, 2], np.arange(n) * 1e-3)  # supinator from column 0
    np.testing.assert_array_equal(x[:, 1], 0.0)  # no pronator channel
    assert np.all(np.diff(t_stream) > 0) and src.reordered == 0 and src.gaps == []
    np.testing.assert_allclose(t_loop - t_stream, src.time_correction_s)
    st = src.delay_stats()
    assert st["n"] == n - src.backlog["n"] and 0 < st["median_ms"] <= st["p99_ms"] <= st["max_ms"]


def test_order_mapping_unit_rules_and_rate():
    o1 = _outlet("amp-nounit", 1, 1000)  # noqa: F841
    with pytest.raises(DeviceError, match="channel 0 declares no unit; pass --emg-unit"):
        LSLEMGSource(LSLStreamConfig(name="amp-nounit")).start()
    src = LSLEMGSource(LSLStreamConfig(name="amp-nounit", unit="uV"))
    src.start()
    assert src.present == ("biceps",) and src.scale[0] == 1e-6
    src.stop()
    o2 = _outlet("amp-slow", 3, 250, units=["V"] * 3)  # noqa: F841
    with pytest.raises(DeviceError, match=r"nominal rate 250 Hz, a sEMG stream needs >= 500 Hz"):
        LSLEMGSource(LSLStreamConfig(name="amp-slow")).start()
    o3 = _outlet("amp-volts", 4, 500, units=["volts"] * 4)
    src = LSLEMGSource(LSLStreamConfig(name="amp-volts"))
    src.start()
    assert src.present == ("biceps", "pronator", "supinator")  # in order; the 4th channel unused
    th = threading.Thread(target=_push_counter, args=(o3, 50, 500.0, 4))
    th.start()
    x, _, _ = _read_until(src, 50)
    th.join()
    np.testing.assert_array_equal(x, np.repeat(np.arange(50.0)[:, None], 3, axis=1))


def test_gap_is_recorded_and_the_stream_carries_on():
    rate = 1000.0
    o = _outlet("amp-gap", 3, rate, units=["V"] * 3)
    src = LSLEMGSource(LSLStreamConfig(name="amp-gap"))
    src.start()
    t0 = _push_counter(o, 300, rate, 3)
    time.sleep(0.05)
    first = src.read()
    _push_counter(o, 300, rate, 3, start=500, t0=t0)  # samples 300..499 never sent: a 200 ms dropout
    x, t, _ = _read_until(src, 300)
    src.stop()
    assert len(first[1]) == 300 and len(t) == 300
    assert len(src.gaps) == 1 and src.gaps[0][2] == 200
    np.testing.assert_array_equal(x[:, 0], np.arange(500, 800))


def test_force_stream_in_newtons_by_axis_label():
    o = _outlet("ft", 6, 1000, labels=["tx", "ty", "tz", "fz", "fy", "fx"], units=["N"] * 6, type_="Force")
    src = LSLForceSensor(LSLStreamConfig(name="ft", type="Force"))
    src.start()
    o.push_chunk(np.array([[0, 0, 0, 3.0, 2.0, 1.0]] * 10))
    x, _, _ = _read_until(src, 10)
    src.stop()
    np.testing.assert_array_equal(x, [[1.0, 2.0, 3.0]] * 10)
    o2 = _outlet("ft-kg", 3, 1000, units=["kg"] * 3, type_="Force")  # noqa: F841
    with pytest.raises(DeviceError, match="unit 'kg' is not a force unit"):
        LSLForceSensor(LSLStreamConfig(name="ft-kg")).start()


def test_devices_lists_the_streams():
    import json

    from typer.testing import CliRunner

    from ewrehab.cli import app

    o = _outlet("amp-listed", 8, 2048, units=["uV"] * 8)  # noqa: F841
    seen = set()
    for _ in range(3):  # one resolve round may miss a stream: try again only then
        r = CliRunner().invoke(app, ["devices", "--json", "--wait", "1"])
        assert r.exit_code == 0, r.output
        seen |= {(s["name"], s["type"], s["channels"], s["rate_hz"]) for s in json.loads(r.output)["lsl"]}
        if ("amp-listed", "EMG", 8, 2048.0) in seen:
            break
    assert ("amp-listed", "EMG", 8, 2048.0) in seen
