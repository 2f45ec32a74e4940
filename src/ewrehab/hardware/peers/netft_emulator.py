"""An ATI Net F/T emulator speaking the RDT protocol on UDP (see :mod:`ewrehab.hardware.netft`):
it waits for a start-streaming request and answers the requester with 36-byte records at the
configured rate, until a stop request or the requested sample count. Faults for tests: skip
(lose) chosen sequence numbers, or send a chosen record after its successor (out of order).

``python -m ewrehab.hardware.peers.netft_emulator --port 49152`` serves on 127.0.0.1."""

from __future__ import annotations

import argparse
import socket
import threading
import time
from typing import Callable

import numpy as np

from ..netft import CMD_START_REALTIME, CMD_STOP, RDT_HEADER, RECORD, REQUEST


def default_wrench(t: float) -> np.ndarray:
    """A slow handle push: (Fx, Fy, Fz) N, (Tx, Ty, Tz) N m at time t (s)."""
    f = 5.0 * np.sin(2 * np.pi * 0.5 * t)
    return np.array([f, 0.5 * f, -2.0, 0.1 * f, 0.0, 0.02])


class NetFTEmulator:
    """A UDP RDT server on ``host`` (127.0.0.1) and ``port`` (0 = any free port; see ``.port``)."""

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 0,
        rate_hz: float = 1000.0,
        counts_per_force: float = 1_000_000.0,
        counts_per_torque: float = 1_000_000.0,
        wrench: Callable[[float], np.ndarray] = default_wrench,
        lose: set[int] = frozenset(),
        late: set[int] = frozenset(),
    ) -> None:
        self.rate_hz = rate_hz
        self.scale = np.array([counts_per_force] * 3 + [counts_per_torque] * 3)
        self.wrench = wrench
        self.lose, self.late = set(lose), set(late)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, port))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.sent_sequences: list[int] = []
        self._running = False
        self._thread: threading.Thread | None = None

    def start(self) -> "NetFTEmulator":
        self._running = True
        self._thread = threading.Thread(target=self._serve, name="netft-emulator", daemon=True)
        self._thread.start()
        return self

    def _serve(self) -> None:
        peer, remaining, seq, held = None, 0, 0, None
        period = 1.0 / self.rate_hz
        t0 = next_t = time.monotonic()
        while self._running:
            try:
                req, addr = self.sock.recvfrom(64) if peer is None else self._poll()
            except socket.timeout:
                continue
            if req is not None:
                if len(req) == REQUEST.size:
                    header, cmd, count = REQUEST.unpack(req)
                    if header == RDT_HEADER and cmd == CMD_START_REALTIME:
                        peer, remaining, next_t = addr, count or -1, time.monotonic()
                    elif header == RDT_HEADER and cmd == CMD_STOP:
                        peer = None
                continue
            now = time.monotonic()
            if now < next_t:
                time.sleep(min(next_t - now, 0.001))
                continue
            next_t += period
            seq += 1
            ft = seq
            counts = np.round(self.wrench(now - t0) * self.scale).astype(np.int64)
            rec = RECORD.pack(seq, ft, 0, *counts.tolist())
            if seq in self.lose:
                pass
            elif seq in self.late:
                held = rec
            else:
                self._send(rec, seq, peer)
                if held is not None:
                    self._send(held, RECORD.unpack(held)[0], peer)
                    held = None
            remaining -= 1
            if remaining == 0:
                peer = None

    def _send(self, rec: bytes, seq: int, peer) -> None:
        try:
            self.sock.sendto(rec, peer)
            self.sent_sequences.append(seq)
        except OSError:
            pass

    def _poll(self):
        """A pending request without blocking, or (None, None)."""
        self.sock.setblocking(False)
        try:
            return self.sock.recvfrom(64)
        except BlockingIOError:
            return None, None
        finally:
            self.sock.settimeout(0.05)

    def stop(self) -> None:
        self._running = False
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        self.sock.close()


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--port", type=int, default=49152)
    ap.add_argument("--rate-hz", type=float, default=1000.0)
    a = ap.parse_args(argv)
    emu = NetFTEmulator(port=a.port, rate_hz=a.rate_hz).start()
    print(f"Net F/T emulator on 127.0.0.1:{emu.port} at {a.rate_hz:g} Hz (Ctrl-C ends)", flush=True)
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        emu.stop()


if __name__ == "__main__":
    main()
