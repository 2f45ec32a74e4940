"""Handle force from an ATI Net F/T sensor over UDP, speaking its RDT protocol (Raw Data
Transfer, ATI Net F/T manual 9620-05-NET FT, section 9).

The host sends an 8-byte request to UDP port 49152: ``uint16 0x1234, uint16 command,
uint32 sample_count`` (big-endian; command 2 = start real-time streaming, 0 = stop; count 0 =
stream until stopped). The sensor answers with 36-byte records ``uint32 rdt_sequence,
uint32 ft_sequence, uint32 status, int32 Fx Fy Fz Tx Ty Tz`` in counts; counts per newton and
per newton-metre come from the configuration (the sensor's calibration page shows them).
A record whose rdt_sequence skips ahead counts the skipped ones as lost; one that goes back is
counted as out of order and dropped, so the samples handed on stay in order.
"""

from __future__ import annotations

import socket
import struct
import threading
import time

import numpy as np
from pydantic import Field

from ..errors import DeviceError, UserInputError
from ..validated import ValidatedModel
from .blocks import SampleRing

RDT_PORT = 49152
RDT_HEADER = 0x1234
CMD_STOP, CMD_START_REALTIME = 0x0000, 0x0002
REQUEST = struct.Struct(">HHI")
RECORD = struct.Struct(">III6i")  # 36 bytes


class NetFTConfig(ValidatedModel):
    """Where the sensor is and how its counts scale (counts per N, counts per N m)."""

    host: str = Field(min_length=1)
    port: int = Field(default=RDT_PORT, ge=1, le=65535)
    counts_per_force: float = Field(default=1_000_000.0, gt=0)
    counts_per_torque: float = Field(default=1_000_000.0, gt=0)
    first_record_timeout_s: float = Field(default=1.0, gt=0, le=30)


def parse_netft(spec: str, **kw) -> NetFTConfig:
    """``HOST[:PORT]`` (the part after ``netft:``) as a configuration."""
    host, _, port = spec.partition(":")
    if port and not port.isdigit():
        raise UserInputError(f"netft address must be HOST[:PORT], got {spec!r}")
    return NetFTConfig(host=host, **({"port": int(port)} if port else {}), **kw)


class NetFTForceSensor:
    """The sensor as a streaming source: ``start`` sends the start-streaming request and waits
    for the first record; a receiver thread puts every record in order into a ring;
    ``read`` returns the records that arrived since the last call: force (n, 3) N and torque
    (n, 3) N m in the sensor frame, the RDT sequence numbers and the loop time of arrival (s,
    ``time.monotonic``). ``lost``, ``out_of_order`` and ``status_errors`` count records."""

    n_channels = 3

    def __init__(self, config: NetFTConfig) -> None:
        self.config = config
        self._ring = SampleRing(7)
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._running = False
        self.lost = 0
        self.out_of_order = 0
        self.status_errors = 0
        self.received = 0
        self._last_seq: int | None = None

    @property
    def address(self) -> str:
        return f"{self.config.host}:{self.config.port}"

    def start(self) -> None:
        c = self.config
        try:
            self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            # room for about a second of records (the kernel caps it at net.core.rmem_max), so a
            # stalled receiver thread loses nothing that a larger buffer could have kept
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            self._sock.settimeout(0.05)
            self._sock.connect((c.host, c.port))
            self._sock.send(REQUEST.pack(RDT_HEADER, CMD_START_REALTIME, 0))
        except OSError as e:
            self._close()
            raise DeviceError(f"Net F/T at {self.address}: start-streaming request failed: {e}") from None
        self._running = True
        self._thread = threading.Thread(target=self._receive, name="netft-rdt", daemon=True)
        self._thread.start()
        t_end = time.monotonic() + c.first_record_timeout_s
        while self.received == 0 and time.monotonic() < t_end:
            time.sleep(0.002)
        if self.received == 0:
            self.stop()
            raise DeviceError(f"Net F/T at {self.address}: no RDT record within {c.first_record_timeout_s:g} s of "
                              "the start-streaming request (check the address and that RDT output is enabled)")

    def _receive(self) -> None:
        buf = bytearray(36 * 40)
        scale = np.array([self.config.counts_per_force] * 3 + [self.config.counts_per_torque] * 3)
        row = np.empty(7)
        while self._running:
            try:
                n = self._sock.recv_into(buf)
            except socket.timeout:
                continue
            except OSError:
                break
            t_loop = time.monotonic()
            for k in range(n // RECORD.size):
                rec = RECORD.unpack_from(buf, k * RECORD.size)
                seq = rec[0]
                if self._last_seq is not None:
                    if seq <= self._last_seq:
                        self.out_of_order += 1
                        continue
                    self.lost += seq - self._last_seq - 1
                self._last_seq = seq
                if rec[2] != 0:
                    self.status_errors += 1
                row[:6] = np.asarray(rec[3:], dtype=float) / scale
                row[6] = seq
                self._ring.push(row, float(seq), t_loop)
                self.received += 1

    def read(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(force (n, 3) N, torque (n, 3) N m, rdt_sequence (n,), t_loop (n,) s) since the last read."""
        data, _, t_loop = self._ring.drain()
        return data[:, :3], data[:, 3:6], data[:, 6].astype(np.int64), t_loop

    @property
    def overflowed(self) -> int:
        """Records overwritten in the ring before a read took them (the reader fell behind)."""
        return self._ring.overflowed

    def stop(self) -> None:
        """Ask the sensor to stop streaming, then close the socket."""
        self._running = False
        if self._sock is not None:
            try:
                self._sock.send(REQUEST.pack(RDT_HEADER, CMD_STOP, 0))
            except OSError:
                pass
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None
        self._close()

    def _close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
