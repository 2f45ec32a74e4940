"""A crashed console is a pause: kill -9 the web server mid-session; the session process holds
the robot by itself within the supervisor's stop time, then stops safely and closes its recording."""

from __future__ import annotations

import time

from console_helpers import QUICK, ConsoleServer

from ewrehab.storage.index import SessionIndex
from ewrehab.storage.session_file import read_session
from runtime_helpers import assert_recording_complete, host_timing

pytestmark = host_timing


def test_killing_the_server_mid_session_holds_then_stops_safely(tmp_path):
    data = tmp_path / "data"
    srv = ConsoleServer(data, "--orphan-stop-s", "1")
    try:
        assert srv.post("/api/patients", {"id": "P-crash"})[0] == 200
        status, r = srv.post("/api/session", {"mode": "active", "duration_s": 300.0, **QUICK})
        assert status == 200, r
        sid = r["session_id"]
        srv.wait_state(("training",))
        time.sleep(0.5)
        srv.proc.kill()  # SIGKILL: no shutdown code of the server runs
        srv.proc.wait(10)
    finally:
        srv.stop()
    index = SessionIndex(data / "index.sqlite")
    deadline = time.monotonic() + 60
    while index.get(sid).state == "running" and time.monotonic() < deadline:
        time.sleep(0.1)
    row = index.get(sid)
    assert row.state == "stopped", row
    rec = read_session(row.folder)
    assert rec.complete
    ev = [(e["t_s"], e["kind"], e["detail"]) for e in rec.events]
    # the console's event has the clock's time when the worker saw the pipe close; the transition
    # has the deadline of the tick that applied it, earlier by however late a loaded machine runs
    # the loop: the hold is the first pause recorded after the event
    i_lost, lost = next((i, t) for i, (t, k, d) in enumerate(ev) if k == "console" and "command channel closed" in d)
    held = next(t for t, k, d in ev[i_lost:] if k == "state" and d.startswith("training -> paused"))
    stopped = next(t for t, k, d in ev if k == "stop" and "console lost for 1 s" in d)
    stop_ms = rec.meta["config"]["limits"]["stop_ms"]
    print(f"server killed: hold {1e3 * (held - lost):.1f} ms after the worker saw its console gone; "
          f"safe stop {stopped - held:.2f} s later")
    assert held - lost <= stop_ms * 1e-3
    assert 0.9 <= stopped - held <= 3.0
    assert rec.meta["end"]["end_state"] == "stopped"
    assert_recording_complete(rec, realtime=True)
