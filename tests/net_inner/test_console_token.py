"""``ewrehab console --host 0.0.0.0`` (only here, inside loopback-only, may a server bind beyond
loopback): refuses to start without a token; with one, every request (pages, API, static files,
the WebSocket) without it is refused."""

import base64
import os
import socket
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from console_helpers import ConsoleServer  # noqa: E402
from runtime_helpers import host_timing  # noqa: E402

pytestmark = host_timing

TOKEN = "off-loopback-token-0123456789"


def test_refuses_to_start_without_a_token(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "EWREHAB_CONSOLE_TOKEN"}
    r = subprocess.run([str(Path(sys.executable).with_name("ewrehab")), "console", "--host", "0.0.0.0", "--port", "1",
                        "--data-dir", str(tmp_path)], capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 2
    assert r.stderr.strip().startswith("error: --host 0.0.0.0 is not loopback: give --token")
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr


def _ws_upgrade(port: int, headers: str = "") -> bytes:
    key = base64.b64encode(os.urandom(16)).decode()
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        s.sendall((f"GET /ws HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                   f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n{headers}\r\n").encode())
        return s.recv(4096)


def test_every_request_without_the_token_is_refused(tmp_path):
    srv = ConsoleServer(tmp_path / "data", "--token", TOKEN, host="0.0.0.0")
    try:
        for path in ("/", "/patients", "/setup", "/live", "/history", "/api/status", "/api/patients",
                     "/static/console.js", "/static/vendor/uplot/uPlot.iife.min.js"):
            assert srv.get(path)[0] == 401, path
            assert srv.get(path, headers={"Authorization": "Bearer not-the-token-0000000"})[0] == 401, path
        assert srv.post("/api/patients", {"id": "P-1"})[0] == 401
        assert srv.post("/api/session/estop")[0] == 401
        auth = {"Authorization": f"Bearer {TOKEN}"}
        assert srv.get("/api/status", headers=auth)[0] == 200
        assert srv.post("/api/patients", {"id": "P-1"}, headers=auth)[0] == 200
        assert srv.get("/patients", headers={"Cookie": f"ewrehab_token={TOKEN}"})[0] == 200
        assert srv.get(f"/patients?token={TOKEN}")[0] == 200
        assert b" 101 " not in _ws_upgrade(srv.port).split(b"\r\n")[0]  # no WebSocket without the token
        assert b" 101 " in _ws_upgrade(srv.port, f"Cookie: ewrehab_token={TOKEN}\r\n").split(b"\r\n")[0]
    finally:
        srv.stop()
