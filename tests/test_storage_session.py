"""Session files: exact round trip of streams at their own rates, reading a live or cut file,
overflow as a recorded fault, no allocation per row, and kill -9 in the middle of a session."""
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from ewrehab.errors import UserInputError
from ewrehab.storage.session_file import SessionWriter, StreamSpec, read_session

TICK = StreamSpec("tick", ("t_s", "q_elbow_rad", "tau_elbow_nm"), 1000.0, ("s", "rad", "N*m"))
EMG = StreamSpec("emg", ("t_s", "emg_biceps_v", "emg_triceps_v", "emg_pronator_v"), 2000.0)
FORCE = StreamSpec("force", ("t_s", "f_x_n"), None)


def _expected(n_tick: int, rng: np.random.Generator):
    tick = np.column_stack([np.arange(n_tick) * 1e-3, rng.standard_normal(n_tick), rng.standard_normal(n_tick)])
    emg = np.column_stack([np.arange(2 * n_tick) * 5e-4, rng.standard_normal((2 * n_tick, 3)) * 1e-4])
    force = np.column_stack([tick[::3, 0] + 1e-4, rng.standard_normal(len(tick[::3]))])
    return tick, emg, force


def _write(folder: Path, n_tick: int, close: bool = True, **kw):
    """Drive a writer as a 1 kHz tick would (in simulated time), sEMG in uneven blocks."""
    tick, emg, force = _expected(n_tick, np.random.default_rng(1))
    w = SessionWriter(folder, [TICK, EMG, FORCE], {"session_id": "s1", "joint": "elbow"}, **kw)
    w.start()
    tb, eb, fb = w.stream("tick"), w.stream("emg"), w.stream("force")
    w.event(0.0, "state", "training")
    j = 0
    sizes = [1, 7, 13, 40, 2, 0, 25]
    for k in range(n_tick):
        tb.next_row()[:] = tick[k]
        if k % 3 == 0:
            fb.next_row()[:] = force[k // 3]
        n = min(sizes[k % len(sizes)], 2 * (k + 1) - j)
        eb.push(emg[j:j + n])
        j += n
        w.poll(k * 1e-3)
    eb.push(emg[j:])
    w.event(n_tick * 1e-3, "state", "stopped")
    if close:
        w.close({"end_state": "stopped", "metrics": {"repetitions": np.int64(3)}})
    return w, tick, emg, force


def _cols(d: dict, spec: StreamSpec) -> np.ndarray:
    return np.column_stack([d[c] for c in spec.columns])


def test_round_trip_exact(tmp_path):
    w, tick, emg, force = _write(tmp_path / "s", 3001)
    s = read_session(tmp_path / "s")
    assert s.complete and s.truncated == []
    np.testing.assert_array_equal(_cols(s.streams["tick"], TICK), tick)
    np.testing.assert_array_equal(_cols(s.streams["emg"], EMG), emg)
    np.testing.assert_array_equal(_cols(s.streams["force"], FORCE), force)
    assert [(e["t_s"], e["kind"], e["detail"]) for e in s.events] == [(0.0, "state", "training"),
                                                                      (3.001, "state", "stopped")]
    assert s.meta["joint"] == "elbow" and s.meta["end"] == {"end_state": "stopped", "metrics": {"repetitions": 3}}
    assert s.meta["storage"]["rows"] == {"tick": 3001, "emg": 6002, "force": 1001}
    assert not s.meta["storage"]["overflowed"] and s.meta["storage"]["lost_rows"] == {"tick": 0, "emg": 0, "force": 0}
    assert StreamSpec.from_dict(s.meta["streams"][0]) == TICK
    # blocks span at most flush_s of samples at the nominal rate
    assert [d["rows_per_block"] for d in s.meta["streams"]] == [50, 100, 64]
    assert not w.overflowed and w.error is None


def test_live_read_and_no_overwrite(tmp_path):
    w, tick, *_ = _write(tmp_path / "s", 500, close=False)
    w.poll(10.0)  # hands the partial blocks over
    deadline = time.monotonic() + 5
    while w.stream("tick").flushed_rows < 500 and time.monotonic() < deadline:
        time.sleep(0.01)
    s = read_session(tmp_path / "s")
    assert not s.complete and s.meta["end"] is None
    np.testing.assert_array_equal(_cols(s.streams["tick"], TICK), tick)
    w.close()
    with pytest.raises(FileExistsError):
        SessionWriter(tmp_path / "s", [TICK], {}).start()
    assert read_session(tmp_path / "s").complete


def test_cut_file_reads_a_prefix(tmp_path):
    """A file cut anywhere (as by a crash mid-write) reads every whole batch before the cut."""
    _write(tmp_path / "s", 1200)
    full = _cols(read_session(tmp_path / "s").streams["tick"], TICK)
    data = (tmp_path / "s" / "tick.arrows").read_bytes()
    cut = tmp_path / "cut"
    shutil.copytree(tmp_path / "s", cut)
    last = 0
    for size in [*range(0, len(data) - 2000, 997), *range(len(data) - 2000, len(data), 41)]:  # finer near the end
        (cut / "tick.arrows").write_bytes(data[:size])
        s = read_session(cut)
        got = _cols(s.streams["tick"], TICK)
        assert not s.complete
        assert last <= len(got) <= len(full)  # a cut inside the end-of-stream marker loses no rows
        np.testing.assert_array_equal(got, full[:len(got)])
        last = len(got)
    assert last >= len(full) - 50  # only the last block is missing at the last cut


def test_no_row_waits_longer_than_flush_s(tmp_path):
    """Driven in simulated time, every row older than flush_s is handed to the writer by poll."""
    w = SessionWriter(tmp_path / "s", [TICK, EMG, FORCE], {}, flush_s=0.05)
    w.start()
    tb, eb, fb = w.stream("tick"), w.stream("emg"), w.stream("force")
    block = np.zeros((20, 4))
    for k in range(3000):
        t = k * 1e-3
        tb.next_row()[0] = t
        if k % 10 == 9:
            eb.push(block)
        if k % 7 == 0:
            fb.next_row()[0] = t
        w.poll(t)
        older = int(np.floor((t - 0.05) * 1e3)) + 1  # ticks 0 .. t - flush_s
        assert tb.handed_rows >= older
        assert eb.handed_rows >= 2 * older - 20  # sEMG arrives in 10 ms blocks
        assert fb.handed_rows >= (older + 6) // 7
    w.close()


def test_overflow_is_recorded(tmp_path):
    w = SessionWriter(tmp_path / "s", [TICK], {}, queue_blocks=4)
    gate = threading.Event()
    drain = w._drain
    w._drain = lambda: (gate.wait(), drain())  # a disk that stalls
    w.start()
    tb = w.stream("tick")
    for k in range(400):  # 8 blocks of 50 rows into a pool of 4
        tb.next_row()[:] = (k * 1e-3, k, -k)
        w.poll(k * 1e-3)
    assert w.overflowed
    gate.set()
    w.close()
    s = read_session(tmp_path / "s")
    got = s.streams["tick"]["t_s"]
    lost = s.meta["storage"]["lost_rows"]["tick"]
    assert lost > 0 and len(got) + lost == 400 and s.meta["storage"]["overflowed"]
    assert np.all(np.isin(got, np.arange(400) * 1e-3)) and np.all(np.diff(got) > 0)
    assert any(e["kind"] == "storage_overflow" for e in s.events)


def test_writer_failure_is_recorded(tmp_path):
    """A disk that fails (here: every write raises) is recorded, never silent, and close returns."""
    w = SessionWriter(tmp_path / "s", [TICK], {}, queue_blocks=64)
    w.start()

    def failing(*_):
        raise OSError(28, "No space left on device")
    w._write_block = failing
    tb = w.stream("tick")
    for k in range(4000):  # 80 blocks of 50 rows, a pool of 64
        tb.next_row()[:] = (k * 1e-3, k, -k)
        w.poll(k * 1e-3)
        if k == 100:
            time.sleep(0.05)  # let the writer meet the failure
            assert w.error is not None and "No space left" in w.error
            assert w.overflowed and tb.lost_rows == 0  # the fault shows at once, before rows are lost
    assert tb.lost_rows > 0
    w.close()
    s = read_session(tmp_path / "s")
    assert not s.complete and "No space left" in s.meta["storage"]["error"]
    assert s.meta["storage"]["lost_rows"]["tick"] == 4000 - len(s.streams["tick"]["t_s"]) == 4000


def test_rows_are_preallocated_views(tmp_path):
    """In steady state next_row hands out the same few preallocated rows again and again."""
    w = SessionWriter(tmp_path / "s", [TICK], {}, queue_blocks=64)
    w.start()
    tb = w.stream("tick")
    seen = set()
    for k in range(20000):
        row = tb.next_row()
        row[:] = (k * 1e-3, 0.0, 0.0)
        seen.add(id(row))
        w.poll(k * 1e-3)
        if k % 50 == 0:
            time.sleep(0.002)  # let the writer recycle blocks, as a real-time tick would
    w.close()
    assert len(seen) <= 64 * 50 and len(seen) < 20000 // 4
    assert len(read_session(tmp_path / "s").streams["tick"]["t_s"]) == 20000


def test_bad_specs_and_folders(tmp_path):
    with pytest.raises(ValueError):
        StreamSpec("tick", ("q_rad", "t_s"), 1000.0)
    with pytest.raises(ValueError):
        StreamSpec("events", ("t_s",), 1000.0)
    with pytest.raises(ValueError):
        SessionWriter(tmp_path, [TICK], {}, flush_s=0.2)
    with pytest.raises(ValueError):
        SessionWriter(tmp_path, [TICK], {"streams": 1})
    with pytest.raises(UserInputError):
        read_session(tmp_path / "nothing")
    w = SessionWriter(tmp_path / "s", [TICK], {})
    w.start()
    with pytest.raises(ValueError):
        w.stream("tick").push(np.zeros((3, 2)))
    w.close()


PRODUCER = Path(__file__).with_name("session_producer.py")


def test_kill_9_keeps_every_flushed_block(tmp_path):
    """A session killed by SIGKILL after ~1 s reads back every block flushed before the kill,
    and nothing produced more than the flush bound (0.1 s) before the kill is missing."""
    sys.path.insert(0, str(PRODUCER.parent))
    from session_producer import emg_values, tick_values

    log = tmp_path / "producer.log"
    folder = tmp_path / "s"
    with open(log, "w") as out:
        p = subprocess.Popen([sys.executable, str(PRODUCER), str(folder)], stdout=out, stderr=subprocess.STDOUT)
        try:
            deadline = time.monotonic() + 60
            while "ready" not in log.read_text() and time.monotonic() < deadline and p.poll() is None:
                time.sleep(0.01)
            assert "ready" in log.read_text(), log.read_text()
            time.sleep(1.0)
            t_kill = time.monotonic()
            os.kill(p.pid, signal.SIGKILL)
        finally:
            p.wait()
    assert p.returncode == -signal.SIGKILL
    rows = [list(map(float, ln.split())) for ln in log.read_text().splitlines()[1:] if ln.count(" ") == 6]
    assert len(rows) > 50  # ~100 reports a second
    s = read_session(folder)
    assert not s.complete and s.meta["end"] is None
    n_tick, n_emg = len(s.streams["tick"]["t_s"]), len(s.streams["emg"]["t_s"])
    k, j = np.arange(n_tick, dtype=np.float64), np.arange(n_emg, dtype=np.float64)
    for c, v in zip(("t_s", "q_elbow_rad", "tau_elbow_nm", "k"), tick_values(k)):
        np.testing.assert_array_equal(s.streams["tick"][c], v)
    for c, v in zip(("t_s", "emg_biceps_v", "emg_triceps_v"), emg_values(j)):
        np.testing.assert_array_equal(s.streams["emg"][c], v)
    last = rows[-1]
    assert n_tick >= last[3] and n_emg >= last[6]  # the writer's last reported flush is all there
    assert n_tick <= last[1] + 20 and n_emg <= last[4] + 40
    older = [r for r in rows if r[0] <= t_kill - 0.1]
    assert older and n_tick >= older[-1][1] and n_emg >= older[-1][4]  # produced > 0.1 s before the kill
    assert s.events[0]["kind"] == "state"
