"""The Net F/T backend against an RDT emulator on 127.0.0.1 (real UDP sockets)."""

import time

import numpy as np
import pytest

from ewrehab.errors import DeviceError, UserInputError
from ewrehab.hardware.netft import NetFTConfig, NetFTForceSensor, parse_netft
from ewrehab.hardware.peers.netft_emulator import NetFTEmulator


def _collect(sensor, n_min, timeout=5.0):
    parts, t_end = [], time.monotonic() + timeout
    while sum(len(p[2]) for p in parts) < n_min and time.monotonic() < t_end:
        time.sleep(0.01)
        parts.append(sensor.read())
    return [np.concatenate([p[i] for p in parts]) for i in range(4)]


def test_streams_every_record_in_order_with_counts_scaled():
    emu = NetFTEmulator(counts_per_force=1000.0, counts_per_torque=2000.0,
                        wrench=lambda t: np.array([1.5, -2.25, 3.0, 0.5, -0.25, 0.125])).start()
    s = NetFTForceSensor(NetFTConfig(host="127.0.0.1", port=emu.port, counts_per_force=1000.0,
                                     counts_per_torque=2000.0))
    s.start()
    f, tq, seq, t = _collect(s, 300)
    s.stop()
    time.sleep(0.05)
    n_sent = len(emu.sent_sequences)
    emu.stop()
    assert len(seq) >= 300
    assert np.all(np.diff(seq) == 1)  # none lost, none reordered, none duplicated
    assert s.lost == 0 and s.out_of_order == 0
    np.testing.assert_allclose(f, np.tile([1.5, -2.25, 3.0], (len(f), 1)))
    np.testing.assert_allclose(tq, np.tile([0.5, -0.25, 0.125], (len(f), 1)))
    assert np.all(np.diff(t) >= 0)
    assert n_sent >= len(seq)  # the stop request ended the stream


def test_lost_and_out_of_order_records_are_counted():
    emu = NetFTEmulator(lose={20, 21, 22}, late={40, 60}).start()
    s = NetFTForceSensor(NetFTConfig(host="127.0.0.1", port=emu.port))
    s.start()
    _, _, seq, _ = _collect(s, 150)
    s.stop()
    emu.stop()
    assert s.lost == 3 + 2  # 20..22 never sent; 40 and 60 skipped over when their successor came first
    assert s.out_of_order == 2  # 40 and 60 arriving after 41 and 61 are dropped
    assert np.all(np.diff(seq) > 0)
    assert not set(seq) & {20, 21, 22, 40, 60}


def test_silent_address_is_a_one_line_device_error():
    emu = NetFTEmulator()  # bound but never started: it answers nothing
    s = NetFTForceSensor(NetFTConfig(host="127.0.0.1", port=emu.port, first_record_timeout_s=0.2))
    with pytest.raises(DeviceError, match=r"Net F/T at 127\.0\.0\.1:\d+: no RDT record"):
        s.start()
    emu.stop()


def test_parse_address():
    assert parse_netft("192.168.1.1").port == 49152
    assert parse_netft("127.0.0.1:5000").port == 5000
    with pytest.raises(UserInputError):
        parse_netft("host:port")
