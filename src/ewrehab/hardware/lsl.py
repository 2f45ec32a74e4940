"""sEMG and handle force from Lab Streaming Layer streams (pylsl).

A stream is resolved by name (and type) with a timeout; the error names what was found instead.
Every sample is pulled, block by block, in order (counted; a timestamp that does not increase is
counted as reordered); LSL's clock offset (``time_correction``, refreshed about once a second)
maps each sample's stream timestamp to the loop clock, and both are kept. On Linux, liblsl's
``local_clock`` is ``CLOCK_MONOTONIC``, the loop's ``time.monotonic``. A gap (consecutive
timestamps further apart than ``gap_factor`` sample periods) is recorded; the stream carries on
when samples return. The delay from a sample's timestamp (on the loop clock) to the read that
hands it to the loop is kept for every sample after the first read (``delay_stats``; the first
read finds what arrived since ``start``, reported as ``backlog``).

sEMG: any nominal rate >= 500 Hz, any channel count >= 1; channels map in order to biceps,
pronator, supinator, or by their ``label`` in the stream description (``biceps``, ``pronator``,
``supinator``, case-insensitive prefixes); a muscle with no channel reads 0 and is reported in
``present``. Values are converted to volts from the channel's ``unit`` (or the configured unit,
which overrides). Force: 3 channels (``fx fy fz`` labels, else the first three), sensor frame, N.

pylsl is imported only when a stream is opened. Running LSL on a shared network sends multicast
discovery: see docs/hardware.md for the localhost-only configuration the tests use.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from pydantic import Field

from ..errors import DeviceError, UserInputError
from ..validated import ValidatedModel

EMG_MUSCLES = ("biceps", "pronator", "supinator")
FORCE_AXES = ("fx", "fy", "fz")
_TO_VOLT = {"v": 1.0, "volt": 1.0, "volts": 1.0, "mv": 1e-3, "millivolt": 1e-3, "millivolts": 1e-3,
            "uv": 1e-6, "µv": 1e-6, "μv": 1e-6, "microvolt": 1e-6, "microvolts": 1e-6}
_TO_NEWTON = {"n": 1.0, "newton": 1.0, "newtons": 1.0, "kn": 1e3}
MIN_EMG_RATE_HZ = 500.0


def _pylsl():
    import pylsl  # noqa: PLC0415  (only once an LSL stream is used: it loads liblsl)
    import pylsl.util  # noqa: PLC0415,F401  (its TimeoutError)

    return pylsl


class LSLStreamConfig(ValidatedModel):
    """Which stream to open and how to read it."""

    name: str = Field(min_length=1)
    type: str | None = None
    resolve_timeout_s: float = Field(default=2.0, gt=0, le=60)
    unit: str | None = None  # overrides the channels' unit field
    gap_factor: float = Field(default=5.0, gt=1, le=1000)  # a gap: timestamps further apart than this many periods
    max_buffer_s: int = Field(default=30, ge=1, le=360)  # liblsl's inlet buffer


def parse_lsl(spec: str, **kw) -> LSLStreamConfig:
    """``NAME`` (the part after ``lsl:``) as a configuration."""
    if not spec:
        raise UserInputError("an LSL source needs a stream name: lsl:NAME")
    return LSLStreamConfig(name=spec, **kw)


def describe(info) -> dict[str, Any]:
    """Name, type, channels, rate, source id and host of a resolved stream."""
    return {"name": info.name(), "type": info.type(), "channels": info.channel_count(),
            "rate_hz": info.nominal_srate(), "source_id": info.source_id(), "hostname": info.hostname()}


def list_streams(wait_s: float = 1.0) -> list[dict[str, Any]]:
    """Every LSL stream visible within ``wait_s`` seconds, as :func:`describe` dicts."""
    return [describe(i) for i in _pylsl().resolve_streams(wait_time=wait_s)]


def _found(streams: list[dict[str, Any]]) -> str:
    if not streams:
        return "found no stream at all"
    return "found: " + ", ".join(f"{s['name']!r} ({s['type'] or 'no type'}, {s['channels']} ch, {s['rate_hz']:g} Hz)"
                                 for s in streams)


def resolve(name: str, type_: str | None, timeout_s: float):
    """The StreamInfo of the stream named ``name`` (and of type ``type_``), or a DeviceError
    naming the streams that were found instead."""
    pylsl = _pylsl()
    pred = f"name='{name}'" + (f" and type='{type_}'" if type_ else "")
    hits = pylsl.resolve_bypred(pred, minimum=1, timeout=timeout_s)
    if hits:
        return hits[0]
    what = f"named {name!r}" + (f" of type {type_!r}" if type_ else "")
    raise DeviceError(f"no LSL stream {what} within {timeout_s:g} s; {_found(list_streams(0.5))}")


class LSLInput:
    """One LSL inlet read in blocks: ``start`` resolves and opens it, ``read`` returns every
    sample that arrived since the last call as ``(data (n, k) SI, t_stream (n,), t_loop (n,))``
    (s; t_loop = t_stream + the clock offset), ``stop`` closes it."""

    kind = "stream"
    min_rate_hz = 0.0

    def __init__(self, config: LSLStreamConfig, block_capacity: int = 8192) -> None:
        self.config = config
        self.block_capacity = block_capacity
        self.inlet = None
        self.received = 0
        self.reordered = 0
        self.gaps: list[tuple[float, float, int]] = []  # (t_stream of last sample before, first after, samples missing)
        self.time_correction_s = 0.0
        self._last_t = None
        self._delays: list[np.ndarray] = []
        self.reads = 0  # reads that delivered samples
        self.backlog = {"n": 0, "oldest_ms": 0.0}  # samples stamped before the first read (and the oldest's wait)
        self._first_read: float | None = None  # loop-clock (monotonic) time of the first read, s
        self._next_correction = 0.0

    def start(self) -> None:
        c = self.config
        pylsl = _pylsl()
        info = resolve(c.name, c.type, c.resolve_timeout_s)
        self.inlet = pylsl.StreamInlet(info, max_buflen=c.max_buffer_s, recover=True)
        try:
            full = self.inlet.info(timeout=c.resolve_timeout_s)
            self.inlet.open_stream(timeout=c.resolve_timeout_s)
            self.time_correction_s = self.inlet.time_correction(timeout=c.resolve_timeout_s)
        except pylsl.util.TimeoutError:
            self.stop()
            raise DeviceError(f"LSL stream {c.name!r}: resolved but did not answer within {c.resolve_timeout_s:g} s") from None
        self.info = describe(full)
        self.rate_hz = full.nominal_srate()
        if self.rate_hz < max(self.min_rate_hz, 1e-9):
            self.stop()
            need = f">= {self.min_rate_hz:g} Hz" if self.min_rate_hz else "a regular rate"
            raise DeviceError(f"LSL stream {c.name!r}: nominal rate {self.rate_hz:g} Hz, a {self.kind} stream needs {need}")
        labels = full.get_channel_labels() or [None] * full.channel_count()
        units = full.get_channel_units() or [None] * full.channel_count()
        self.columns, self.scale = self._map_channels([(l or "").strip().lower() for l in labels], units)
        self._buf = np.zeros((self.block_capacity, full.channel_count()), dtype=np.float64 if full.channel_format() == pylsl.cf_double64 else np.float32)
        self._next_correction = time.monotonic() + 1.0

    def _map_channels(self, labels: list[str], units: list[str | None]) -> tuple[np.ndarray, np.ndarray]:
        """Column of the stream for each output channel (-1: none) and its scale to SI."""
        raise NotImplementedError

    def _unit_scale(self, table: dict[str, float], unit: str | None, channel: int, si: str, flag: str) -> float:
        u = self.config.unit or unit
        if not u:
            raise DeviceError(f"LSL stream {self.config.name!r}: channel {channel} declares no unit; pass {flag}")
        try:
            return table[u.strip().lower()]
        except KeyError:
            raise DeviceError(f"LSL stream {self.config.name!r}: channel {channel} unit {u!r} is not a {si} unit "
                              f"({', '.join(sorted(table))})") from None

    def read(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every sample since the last read: (data (n, k) SI, t_stream (n,) s, t_loop (n,) s)."""
        now = time.monotonic()
        if now >= self._next_correction:
            self.time_correction_s = self.inlet.time_correction(timeout=0.0)
            self._next_correction = now + 1.0
        blocks, stamps = [], []
        while True:
            x, ts = self.inlet.pull_chunk(timeout=0.0, max_samples=self.block_capacity, dest_obj=self._buf, as_numpy=True)
            if len(ts) == 0:
                break
            blocks.append(np.array(x, dtype=float))
            stamps.append(np.asarray(ts, dtype=float))
            if len(ts) < self.block_capacity:
                break
        k = len(self.columns)
        if not blocks:
            return np.zeros((0, k)), np.zeros(0), np.zeros(0)
        raw, t_stream = (blocks[0], stamps[0]) if len(blocks) == 1 else (np.concatenate(blocks), np.concatenate(stamps))
        out = np.zeros((len(t_stream), k))
        for j, col in enumerate(self.columns):
            if col >= 0:
                out[:, j] = raw[:, col] * self.scale[j]
        self._check_timing(t_stream)
        t_loop = t_stream + self.time_correction_s
        if self._first_read is None:
            self._first_read = now
        # what waited since before the loop's first read (LSL may hand it over in several reads)
        # is the backlog, not a delay of the loop
        old = int(np.searchsorted(t_loop, self._first_read)) if t_loop[0] < self._first_read else 0
        if old:
            b = self.backlog
            b["n"] += old
            b["oldest_ms"] = max(b["oldest_ms"], float((now - t_loop[0]) * 1e3))
        if old < len(t_loop):
            self._delays.append(now - t_loop[old:])
        self.reads += 1
        self.received += len(t_stream)
        return out, t_stream, t_loop

    def _check_timing(self, t: np.ndarray) -> None:
        prev = np.concatenate(([self._last_t], t[:-1])) if self._last_t is not None else t[:-1]
        cur = t if self._last_t is not None else t[1:]
        dt = cur - prev
        self.reordered += int(np.count_nonzero(dt <= 0))
        period = 1.0 / self.rate_hz
        for i in np.flatnonzero(dt > self.config.gap_factor * period):
            self.gaps.append((float(prev[i]), float(cur[i]), int(round(dt[i] / period)) - 1))
        self._last_t = float(t[-1])

    def delay_stats(self) -> dict[str, float]:
        """Sample-to-use delay on the loop clock: count, median, p99 and max (ms), of the samples
        stamped after the first read (those before it waited since ``start``: ``backlog``)."""
        d = np.concatenate(self._delays) if self._delays else np.zeros(0)
        if d.size == 0:
            return {"n": 0, "median_ms": float("nan"), "p99_ms": float("nan"), "max_ms": float("nan")}
        return {"n": int(d.size), "median_ms": float(np.median(d) * 1e3), "p99_ms": float(np.percentile(d, 99) * 1e3),
                "max_ms": float(d.max() * 1e3)}

    def stop(self) -> None:
        if self.inlet is not None:
            self.inlet.close_stream()
            self.inlet = None


class LSLEMGSource(LSLInput):
    """sEMG from LSL: ``read`` gives (n, 3) volts in the order biceps, pronator, supinator."""

    kind = "sEMG"
    min_rate_hz = MIN_EMG_RATE_HZ

    def _map_channels(self, labels, units):
        cols = _by_label(labels, EMG_MUSCLES)
        self.present = tuple(m for m, c in zip(EMG_MUSCLES, cols) if c >= 0)
        scale = np.array([self._unit_scale(_TO_VOLT, units[c], c, "voltage", "--emg-unit") if c >= 0 else 0.0 for c in cols])
        return cols, scale


class LSLForceSensor(LSLInput):
    """Handle force from LSL: ``read`` gives (n, 3) N in the sensor frame (fx, fy, fz)."""

    kind = "force"

    def _map_channels(self, labels, units):
        if len(labels) < 3:
            raise DeviceError(f"LSL stream {self.config.name!r}: a force stream needs 3 channels (fx, fy, fz), it has {len(labels)}")
        cols = _by_label(labels, FORCE_AXES)
        return cols, np.array([self._unit_scale(_TO_NEWTON, units[c], c, "force", "a force unit") for c in cols])


def _by_label(labels: list[str], names: tuple[str, ...]) -> np.ndarray:
    """Stream column of each name: by label if any label matches a name, else in order."""
    hit = [next((i for i, l in enumerate(labels) if l.startswith(n)), -1) for n in names]
    if any(h >= 0 for h in hit):
        return np.array(hit)
    return np.array([i if i < len(labels) else -1 for i in range(len(names))])
