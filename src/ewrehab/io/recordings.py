"""Load and save recordings of sEMG (and handle force) from CSV/TSV/TXT, Parquet, XDF and C3D files.

Everything leaves here in SI units on a uniform time grid: ``t`` in s from 0, sEMG in V,
force in N (see :class:`Recording`). Units come from the column names (``biceps_mv``,
``Biceps (mV)``, ``"RT BICEPS BR., uV"``, ``force_n``, ``time_ms``, ``X[s]``; XDF and C3D: the
channel unit in the header) or from ``--emg-unit`` / ``--force-unit``. Text tables are parsed by
pandas: the delimiter is sniffed (tab, ``;``, ``,``, ``|`` or spaces), quoted fields may hold
delimiters, ``;``- or tab-separated files may use a decimal comma, a UTF-8 byte-order mark is
skipped, rows may be of any width; ``#`` and ``%`` lines (OpenBCI) are comments, and a
``Sampling Rate`` / ``Sample Rate`` line in them or in a free preamble declares the rate.

:func:`open_recording` checks a file and returns a :class:`RecordingReader` whose
:meth:`~RecordingReader.blocks` yields it in blocks, so that text and Parquet recordings of any
length are read with bounded memory; :func:`load_recording` joins the blocks. Rules for bad
input (each raises :class:`~ewrehab.errors.UserInputError` with a one-line message):

- time must be finite and strictly increasing, and every sample within 25 % of a sample
  period of the fitted uniform grid (small clock jitter is accepted and replaced by the grid;
  dropped samples or gaps are rejected, nothing is resampled); ``--no-time`` ignores a time
  column (a jittery one, e.g. OpenBCI's Unix timestamps) and takes the rate from ``--fs-hz`` or
  the header;
- the rate is the declared one (XDF ``nominal_srate``, C3D ``ANALOG:RATE``, a text header's rate)
  or the one fitted to the timestamps; ``--fs-hz`` and a declared rate must agree with the
  timestamps within 0.5 %; below 500 Hz is rejected;
- non-finite values and physically impossible ones (sEMG beyond ±``EMG_RANGE_V``, force beyond
  ±``FORCE_RANGE_N``: glitch cells, not signal) in a used column: runs of at most
  ``max_nan_run`` samples, together at most 1 % of the column, are filled by linear
  interpolation (said in ``notes``); anything more is rejected;
- a used column without a unit, with an unknown unit, or whose unit contradicts the flag is
  rejected (``--emg-unit counts`` accepts raw ADC counts: not volts, only for onset/shape
  analysis; ``Recording.emg_unit`` then says "counts");
- an XDF file that ends without its stream footers (a recorder that crashed, a cut copy) is
  read up to where it ends, and ``notes`` say so and how many samples the footer promised.
"""

from __future__ import annotations

import csv
import logging
import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import UserInputError
from .atomic import atomic_path
from .c3d import read_c3d_analogs
from .xdf_write import XdfStream, write_xdf

MIN_FS_HZ = 500.0
JITTER_TOL = 0.25  # largest allowed distance of a timestamp from the uniform grid, in sample periods
RATE_TOL = 0.005  # largest allowed relative disagreement between declared/given and measured rates
MAX_NAN_FRACTION = 0.01
EMG_RANGE_V = 10.0  # no sEMG amplifier's input range reaches this: a larger value is a glitch
FORCE_RANGE_N = 1e4  # ten times the strongest human pull on a handle: beyond any handle force sensor
COUNTS_RANGE = 2.0**31  # beyond a 32-bit ADC word
BLOCK_SAMPLES = 1 << 16  # rows per block when reading in blocks

TEXT_EXT = (".csv", ".tsv", ".txt")
PARQUET_EXT = (".parquet", ".pq")
XDF_EXT = (".xdf", ".xdfz")
C3D_EXT = (".c3d",)

_VOLT = {
    "v": 1.0, "volt": 1.0, "volts": 1.0,
    "mv": 1e-3, "millivolt": 1e-3, "millivolts": 1e-3,
    "uv": 1e-6, "µv": 1e-6, "μv": 1e-6, "microvolt": 1e-6, "microvolts": 1e-6,
}  # fmt: skip
_EMG_UNITS = {**_VOLT, "counts": 1.0}
_FORCE_UNITS = {"n": 1.0, "newton": 1.0, "newtons": 1.0, "kn": 1e3}
_TIME_UNITS = {"s": 1.0, "sec": 1.0, "seconds": 1.0, "ms": 1e-3, "us": 1e-6, "µs": 1e-6, "μs": 1e-6}
_EMG_SHOWN, _FORCE_SHOWN, _TIME_SHOWN = "V, mV, uV or counts", "N or kN", "s, ms or us"
# Recognised as unit suffixes in names, but not accepted for sEMG, force or time.
_OTHER_UNITS = {"deg", "degrees", "rad", "nm", "kgf", "lbf", "hz", "mm"}
_KNOWN_UNITS = set(_EMG_UNITS) | set(_FORCE_UNITS) | set(_TIME_UNITS) | _OTHER_UNITS
_TIME_NAMES = ("time", "t", "timestamp", "timestamps", "time_stamp", "seconds")
_TIME_NAMES_WITH_UNIT = ("x",)  # Delsys exports: X[s]

_PAREN_UNIT = re.compile(r"^(.*\S)\s*[(\[]\s*([^()\[\]]*?)\s*[)\]]$")
_COMMA_UNIT = re.compile(r"^(.*\S)\s*,\s*([A-Za-zµμ]+)$")  # "RT BICEPS BR., uV"
_SUFFIX_UNIT = re.compile(r"^(.+?)_([A-Za-zµμ]+)$")
_CHANNEL_LINE = re.compile(r"^\s*channel\s+\d+\s*:\s*'([^']*)'.*?engineering units:\s*([^,]+)", re.I)
_LABELS_LINE = re.compile(r"^labels?\s*:?=?\s*(.+)$", re.I)
_RATE_LINE = re.compile(r"sampl(?:e|ing)[\s_-]*(?:rate|frequency)[^:=\d]*[:=]+\s*\"?\s*(\d+(?:\.\d*)?)", re.I)
_COMMENT = ("#", "%")
_HEAD_LINES = 2000  # lines sniffed for the layout (rows of any width)


@dataclass
class Recording:
    """A recording on a uniform grid: ``fs_hz`` Hz, ``t`` (n,) s from 0, ``emg`` (n, k) V,
    ``force`` (n,) N (or (n, m) for several force columns) or None.

    ``emg_names`` are the channel names without unit suffix; ``extra`` holds the other numeric
    columns of the file as stored (name as in the file, unit not converted); ``notes`` says what
    the loader repaired or assumed; ``emg_unit`` is "V", or "counts" for raw ADC values.
    """

    fs_hz: float
    t: np.ndarray
    emg: np.ndarray
    emg_names: list[str]
    force: np.ndarray | None
    source: str
    extra: dict[str, np.ndarray] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    emg_unit: str = "V"

    def __post_init__(self) -> None:
        n = len(self.t)
        if self.emg.shape != (n, len(self.emg_names)):
            raise ValueError(f"emg has shape {self.emg.shape}, expected ({n}, {len(self.emg_names)})")
        if self.force is not None and (self.force.ndim not in (1, 2) or self.force.shape[0] != n):
            raise ValueError(f"force has shape {self.force.shape}, expected ({n},) or ({n}, m)")

    @property
    def duration_s(self) -> float:
        """Length in s (number of samples / rate)."""
        return len(self.t) / self.fs_hz


def _one_line(e: object) -> str:
    return " ".join(str(e).split())


def _split_unit(name: str) -> tuple[str, str | None]:
    """``'Biceps (mV)'`` -> ``('Biceps', 'mV')``; ``'biceps_mv'`` -> ``('biceps', 'mv')``;
    ``'RT BICEPS BR., uV'`` -> ``('RT BICEPS BR.', 'uV')``; ``'emg_left'`` -> no unit."""
    m = _PAREN_UNIT.match(name)
    if m:
        return m.group(1), (m.group(2) or None)
    for rx in (_COMMA_UNIT, _SUFFIX_UNIT):
        m = rx.match(name)
        if m and m.group(2).lower() in _KNOWN_UNITS:
            return m.group(1), m.group(2)
    return name, None


def _check_flag(value: str | None, table: dict[str, float], flag: str, shown: str) -> str | None:
    if value is None:
        return None
    if value.strip().lower() not in table:
        raise UserInputError(f"unknown {flag} {value!r} (use {shown})")
    return value.strip()


def _to_float(values: np.ndarray, col: str, offset: int = 0) -> np.ndarray:
    """Numbers of a column (sample indices in messages count from ``offset``)."""
    a = np.asarray(values)
    if a.dtype.kind in "biuf":
        return a.astype(np.float64)
    if a.dtype.kind == "m":
        return a.astype("timedelta64[ns]").astype(np.int64) * 1e-9
    if a.dtype.kind == "M":
        return a.astype("datetime64[ns]").astype(np.int64) * 1e-9
    s = pd.to_numeric(pd.Series(a, dtype=object), errors="coerce").to_numpy(dtype=np.float64)
    bad = np.flatnonzero(np.isnan(s) & ~pd.isna(pd.Series(a, dtype=object)).to_numpy())
    if bad.size:
        raise UserInputError(f"column '{col}' is not numeric: {str(a[bad[0]])[:30]!r} at sample {offset + bad[0]}")
    return s


# ---------------------------------------------------------------- sources: columns read in blocks

ColumnReader = Callable[[list[int], int], Iterator[list[np.ndarray]]]


@dataclass
class _Block:
    """Columns sharing one clock: a whole table, one XDF stream or a C3D file's analog channels.

    ``read(columns, rows)`` yields the listed columns in blocks of at most ``rows`` rows.
    ``t`` holds in-memory timestamps (XDF); a table's time column is ``time_idx``.
    """

    name: str
    kind: str  # XDF stream type in lower case, "" for tables
    names: list[str]
    read: ColumnReader
    t: np.ndarray | None = None  # s, as in the file
    time_idx: int | None = None
    declared_fs: float | None = None
    is_xdf: bool = False


def _memory_reader(arrays: list[np.ndarray]) -> ColumnReader:
    def read(columns: list[int], rows: int) -> Iterator[list[np.ndarray]]:
        n = len(arrays[0]) if arrays else 0
        for i in range(0, max(n, 1), rows):
            yield [arrays[j][i:i + rows] for j in columns]
    return read


# ---------------------------------------------------------------- text tables


@dataclass
class _Layout:
    names: list[str]
    declared: float | None
    sep: str | None
    decimal: str
    skiprows: int


def _fields(line: str, delim: str | None) -> list[str]:
    if delim is None:
        return line.split()
    return [f.strip() for f in next(csv.reader([line], delimiter=delim, skipinitialspace=True), [""])]


def _is_number(field: str, decimal: str = ".") -> bool:
    try:
        float(field.replace(",", ".") if decimal == "," else field)
    except ValueError:
        return False
    return True


def _is_number_row(line: str, delim: str | None, nf: int, decimal: str) -> bool:
    """A data row: ``nf`` fields, mostly numbers (a text column such as a phase label may remain);
    the first 32 filled fields decide, so that very wide rows are judged quickly."""
    fields = _fields(line, delim)
    filled = [f for f in fields if f][:32]
    return len(fields) == nf and (not filled or 2 * sum(_is_number(f, decimal) for f in filled) > len(filled))


_DECIMAL_COMMA = re.compile(r"^[+-]?\d*,\d+(?:[eE][+-]?\d+)?$")


def _sniff_text(path: Path) -> _Layout:
    """The layout of a delimited text table: comment lines and a free preamble (as in the UCI
    lower-limb files) may precede an optional header row (or a names row over a units row)
    and the numeric rows."""
    lines: list[str] = []
    with open(path, encoding="utf-8-sig", errors="replace", newline="") as f:
        for line in f:
            if len(lines) >= _HEAD_LINES:
                break
            lines.append(line)
    complete = lines and (lines[-1].endswith(("\n", "\r")) or len(lines) < _HEAD_LINES)
    lines = [ln.rstrip("\r\n") for ln in lines]
    if lines and not complete:
        lines = lines[:-1]
    kind = ["blank" if not ln.strip() else "comment" if ln.lstrip().startswith(_COMMENT) else "row" for ln in lines]
    rows = [i for i, k in enumerate(kind) if k == "row"]
    if not rows:
        raise UserInputError(f"{path.name} has no data rows")
    sample = [lines[i] for i in rows[-50:]]
    delim = next((d for d in ("\t", ";", ",", "|")
                  if d in sample[-1] and len({len(_fields(ln, d)) for ln in sample[-20:]}) == 1), None)
    if delim is None and len({len(ln.split()) for ln in sample[-20:]}) != 1:
        raise UserInputError(f"cannot tell the column layout of {path.name}: rows have different numbers of fields")
    cells = [c for ln in sample[-20:] for c in _fields(ln, delim)]
    decimal = "," if delim != "," and any(_DECIMAL_COMMA.match(c) for c in cells) and not any(
        "." in c and _is_number(c) for c in cells) else "."
    nf = len(_fields(sample[-1], delim))
    start = None
    for i in reversed(rows):
        if not _is_number_row(lines[i], delim, nf, decimal):
            break
        start = i
    if start is None:
        raise UserInputError(f"{path.name}: the last line is not a row of {nf} values, mostly numbers")

    def fields(i: int) -> list[str] | None:
        if i >= 0 and kind[i] == "row" and len(_fields(lines[i], delim)) == nf:
            return [f.strip('"').strip() for f in _fields(lines[i], delim)]
        return None

    header = fields(start - 1)
    pre_end = start - 1 if header else start
    if header and nf > 1 and fields(start - 2) and not _is_number_row(lines[start - 2], delim, nf, decimal):
        names_row = fields(start - 2)  # a names row above a units row
        header = [f"{a} ({b})" if b else a for a, b in zip(names_row, header)]
        pre_end = start - 2
    if any(kind[i] == "row" and _is_number_row(lines[i], delim, nf, decimal) for i in range(pre_end)):
        i = max(i for i in rows if i < start)  # the text row just above the numeric block
        raise UserInputError(f"{path.name}: line {i + 1} ({lines[i][:40]!r}) is not numbers but has numeric rows above it")
    preamble = [lines[i] for i in range(pre_end) if kind[i] == "row"]
    comments = [lines[i].lstrip()[1:].strip() for i in range(pre_end) if kind[i] == "comment"]

    names = header
    if names is None:
        chans = [m for m in map(_CHANNEL_LINE.match, preamble) if m]
        if len(chans) == nf:
            names = [f"{m.group(1).strip()} ({m.group(2).strip()})" for m in chans]
    if names is None:
        for c in comments:
            m = _LABELS_LINE.match(c)
            if m and len(re.split(r"[\s,;]+", m.group(1).strip())) == nf:
                names = re.split(r"[\s,;]+", m.group(1).strip())
    names = [nm or f"col{j + 1}" for j, nm in enumerate(names or [""] * nf)]
    declared = next((float(m.group(1)) for m in map(_RATE_LINE.search, comments + preamble) if m), None)
    return _Layout(names, declared, delim, decimal, start)


def _text_reader(path: Path, lay: _Layout) -> ColumnReader:
    def read(columns: list[int], rows: int) -> Iterator[list[np.ndarray]]:
        try:
            reader = pd.read_csv(path, sep=r"\s+" if lay.sep is None else lay.sep, header=None, skiprows=lay.skiprows,
                                 skipinitialspace=True, decimal=lay.decimal, encoding="utf-8-sig",
                                 usecols=sorted(set(columns)), chunksize=rows, dtype=None, low_memory=False)
            for df in reader:
                yield [df[j].to_numpy() for j in columns]
        except (ValueError, pd.errors.ParserError) as e:
            if _interrupted(e):  # Ctrl-C inside pandas' C reader comes out as a ParserError
                raise KeyboardInterrupt from None
            raise UserInputError(f"cannot parse {path.name}: {_one_line(e)}") from None
    return read


def _interrupted(e: BaseException | None) -> bool:
    """Whether ``e`` or an exception it came from is a KeyboardInterrupt."""
    seen = set()
    while e is not None and id(e) not in seen:
        if isinstance(e, KeyboardInterrupt):
            return True
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return False


def _table_block(path: Path, names: list[str], read: ColumnReader, declared: float | None) -> _Block:
    return _Block(name=path.name, kind="", names=names, read=read, declared_fs=declared)


def _choose_time(block: _Block, time_col: str | None, no_time: bool, first_emg: int) -> None:
    """Set the table's time column: ``--time-col``, else the one column named like time (with
    several, as in Delsys exports with an ``X[s]`` before each channel, the nearest one left of
    the first sEMG column); none with ``--no-time``."""
    if no_time:
        return
    if time_col is not None:
        block.time_idx = _find([block], time_col, "", flag="--time-col")[1]
    else:
        hits = []
        for j, c in enumerate(block.names):
            base, unit = _split_unit(c)
            if (unit or "s").lower() not in _TIME_UNITS:
                continue
            if base.lower() in _TIME_NAMES or (unit is not None and base.lower() in _TIME_NAMES_WITH_UNIT):
                hits.append(j)
        if len(hits) > 1:
            left = [j for j in hits if j < first_emg]
            if not left:
                raise UserInputError(f"several time columns in {block.name} "
                                     f"({', '.join(block.names[j] for j in hits)}); pass --time-col or --no-time")
            hits = left[-1:]
        if not hits:
            return
        block.time_idx = hits[0]
    unit = (_split_unit(block.names[block.time_idx])[1] or "s").lower()
    if unit not in _TIME_UNITS:
        raise UserInputError(f"unknown time unit {unit!r} in column '{block.names[block.time_idx]}' (use {_TIME_SHOWN})")
    block.name = f"{block.name} (time column '{block.names[block.time_idx]}')"


def _time_scale(block: _Block) -> float:
    return _TIME_UNITS[(_split_unit(block.names[block.time_idx])[1] or "s").lower()]


def _parquet_block(path: Path) -> _Block:
    import pyarrow.parquet as pq

    try:
        pf = pq.ParquetFile(path)
        names = [str(c) for c in pf.schema_arrow.names]
    except Exception as e:  # pyarrow raises many types for a bad file
        raise UserInputError(f"cannot read Parquet file {path.name}: {_one_line(e)}") from None

    def read(columns: list[int], rows: int) -> Iterator[list[np.ndarray]]:
        want = sorted(set(columns))
        try:
            for batch in pf.iter_batches(batch_size=rows, columns=[names[j] for j in want]):
                arrays = {j: batch.column(i).to_numpy(zero_copy_only=False) for i, j in enumerate(want)}
                yield [arrays[j] for j in columns]
        except Exception as e:
            raise UserInputError(f"cannot read Parquet file {path.name}: {_one_line(e)}") from None
    return _table_block(path, names, read, None)


# ---------------------------------------------------------------- XDF


def _xdf_channels(info: dict, k: int) -> tuple[list[str | None], list[str | None]]:
    labels: list[str | None] = [None] * k
    units: list[str | None] = [None] * k
    try:
        chans = info["desc"][0]["channels"][0]["channel"]
    except (KeyError, IndexError, TypeError):
        chans = []
    for j, ch in enumerate(chans[:k]):
        if isinstance(ch, dict):
            labels[j] = (ch.get("label") or [None])[0]
            units[j] = (ch.get("unit") or [None])[0]
    return labels, units


class _Collect(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


def _read_xdf(path: Path, notes: list[str]) -> list[_Block]:
    import pyxdf

    log = logging.getLogger("pyxdf")
    saved = (log.level, log.propagate, log.handlers[:])
    caught = _Collect()
    log.handlers[:] = [caught]  # pyxdf's own lines never reach the terminal; ours say what matters
    log.propagate = False
    log.setLevel(logging.WARNING)
    try:
        streams, _ = pyxdf.load_xdf(str(path))
    except Exception as e:  # pyxdf raises bare Exception/IOError for unreadable files
        raise UserInputError(f"cannot read XDF file {path.name}: {_one_line(e)}") from None
    finally:
        log.setLevel(saved[0])
        log.propagate = saved[1]
        log.handlers[:] = saved[2]
    blocks = []
    for s in streams:
        info = s["info"]
        if info["channel_format"][0] == "string" or len(s["time_stamps"]) == 0:
            continue
        x = np.asarray(s["time_series"], dtype=np.float64)
        name = info["name"][0] or f"stream {info['stream_id']}"
        labels, units = _xdf_channels(info, x.shape[1])
        names = [(lab or f"{name}_{j + 1}") + (f" ({u})" if u else "") for j, (lab, u) in enumerate(zip(labels, units))]
        t = np.asarray(s["time_stamps"], dtype=np.float64)
        footer = s.get("footer") or {}
        if not footer:
            notes.append(f"{path.name} is truncated: stream {name} ends without its footer after {len(t)} samples "
                         f"(t = {t[-1] - t[0]:.3f} s); samples recorded after that are lost")
        else:
            try:
                promised = int(footer["info"]["sample_count"][0])
            except (KeyError, IndexError, TypeError, ValueError):
                promised = len(t)
            if promised > len(t):
                notes.append(f"{path.name}: stream {name} has {len(t)} of the {promised} samples its footer "
                             f"declares; {promised - len(t)} are lost")
        nominal = float(info["nominal_srate"][0])
        blocks.append(_Block(name=name, kind=(info["type"][0] or "").lower(), names=names,
                             read=_memory_reader([x[:, j] for j in range(x.shape[1])]), t=t,
                             declared_fs=nominal if nominal > 0 else None, is_xdf=True))
    if not blocks:
        lost = "; ".join(_one_line(r.getMessage()) for r in caught.records[:1])
        raise UserInputError(f"{path.name} has no numeric stream with samples" + (f" ({lost})" if lost else ""))
    return blocks


# ---------------------------------------------------------------- C3D


def _c3d_block(path: Path) -> _Block:
    """The analog channels of a C3D file."""
    a = read_c3d_analogs(path)
    return _Block(name=path.name, kind="", names=a.names, read=_memory_reader(list(a.data)), declared_fs=a.rate_hz)


# ---------------------------------------------------------------- checks


def _find(blocks: list[_Block], name: str, role: str, flag: str = "") -> tuple[_Block, int]:
    """Column ``name`` (exact, then without unit suffix, then case-insensitive); XDF also takes
    ``'Stream/label'``. Ties across XDF streams go to the stream whose type contains ``role``."""
    scope, want = blocks, name
    if "/" in name and blocks[0].is_xdf:
        sname, _, rest = name.partition("/")
        if any(b.name == sname for b in blocks):
            scope, want = [b for b in blocks if b.name == sname], rest
    rules = (
        lambda c: c == want,
        lambda c: _split_unit(c)[0] == want,
        lambda c: c.casefold() == want.casefold(),
        lambda c: _split_unit(c)[0].casefold() == want.casefold(),
    )
    hits: list[tuple[_Block, int]] = []
    for rule in rules:
        hits = [(b, j) for b in scope for j, c in enumerate(b.names) if j != b.time_idx and rule(c)]
        if hits:
            break
    if len(hits) > 1 and role:
        hits = [h for h in hits if role in h[0].kind] or hits
    if len(hits) > 1:
        found = ", ".join(f"'{b.names[j]}' in {b.name}" for b, j in hits)
        raise UserInputError(f"column '{name}' is ambiguous: {found} (XDF: write it as 'Stream/label')")
    if not hits:
        avail = "; ".join(
            f"{b.name}: " + (", ".join(b.names[:30]) + (" ..." if len(b.names) > 30 else "") or "-") for b in blocks
        )
        raise UserInputError(f"no column '{name}'{' for ' + flag if flag else ''}; available in {avail}")
    return hits[0]


class _GridFit:
    """Streaming least-squares uniform grid through timestamps; rejects disorder and gaps.

    :meth:`add` takes the timestamps block by block (first pass), :attr:`rate` is then the
    fitted rate, and :meth:`check` (second pass) rejects a sample off the grid by more than
    ``JITTER_TOL`` periods.
    """

    def __init__(self, where: str) -> None:
        self.where = where
        self.n = 0
        self.t0: float | None = None
        self.last = np.nan
        self.sum_t = 0.0
        self.sum_it = 0.0

    def add(self, t: np.ndarray) -> None:
        if t.size == 0:
            return
        bad = np.flatnonzero(~np.isfinite(t))
        if bad.size:
            raise UserInputError(f"time in {self.where} is not finite at sample {self.n + bad[0]}")
        if self.t0 is None:
            self.t0 = float(t[0])
        rel = t - self.t0
        steps = np.diff(np.concatenate(([self.last], rel))) if self.n else np.diff(rel)
        step_bad = np.flatnonzero(~(steps > 0))
        if step_bad.size:
            i = self.n + step_bad[0] + (0 if self.n else 1)
            prev = self.last if i == self.n else rel[i - self.n - 1]
            raise UserInputError(f"time in {self.where} is not strictly increasing at sample {i} "
                                 f"({prev:.6g} s -> {rel[i - self.n]:.6g} s from start; a jittery clock? pass --no-time "
                                 "and the rate with --fs-hz)")
        i = np.arange(self.n, self.n + len(t), dtype=np.float64)
        self.sum_t += float(np.sum(rel))
        self.sum_it += float(np.dot(i, rel))
        self.n += len(t)
        self.last = float(rel[-1])

    def _line(self) -> tuple[float, float]:
        n = self.n
        if n < 2:
            raise UserInputError(f"{self.where} has fewer than 2 samples")
        i_mean = (n - 1) / 2
        sxx = n * (n * n - 1) / 12.0
        slope = (self.sum_it - n * i_mean * (self.sum_t / n)) / sxx
        return self.sum_t / n - slope * i_mean, slope

    @property
    def rate(self) -> float:
        return 1.0 / self._line()[1]

    def check(self, t: np.ndarray, offset: int) -> None:
        a, slope = self._line()
        rel = t - self.t0
        resid = rel - (a + slope * np.arange(offset, offset + len(t)))
        w = np.flatnonzero(np.abs(resid) > JITTER_TOL * slope)
        if w.size:
            k = w[0]
            raise UserInputError(
                f"time in {self.where} is not uniformly sampled: sample {offset + k} ({rel[k]:.4f} s) is "
                f"{abs(resid[k]) * 1e3:.3g} ms off the {1 / slope:.6g} Hz grid, more than {JITTER_TOL:.0%} of a period "
                "(dropped samples or a gap? resample it, or pass --no-time and the rate with --fs-hz)"
            )


def _uniform_rate(t: np.ndarray, where: str) -> float:
    """Rate (Hz) of the least-squares uniform grid through in-memory timestamps ``t``."""
    fit = _GridFit(where)
    fit.add(np.asarray(t, dtype=np.float64))
    fit.check(t, 0)
    return fit.rate


def _snap(fs: float) -> float:
    """An integer rate when within 1 ppm of one (so 1000 Hz round-trips as 1000.0)."""
    r = round(fs)
    return float(r) if r > 0 and abs(fs - r) <= 1e-6 * fs else fs


class _GapFiller:
    """Streaming repair of one column: runs of at most ``max_run`` bad samples (non-finite, or
    beyond ``±limit`` in the column's own unit) become the straight line between their
    neighbours; longer runs, or more than ``MAX_NAN_FRACTION`` of the column, are rejected.

    :meth:`push` returns the repaired samples it can already settle (a bad run at the end of a
    block waits for the next block); :meth:`finish` returns the rest and adds the note.
    """

    def __init__(self, col: str, limit: float, shown_limit: str, max_run: int, fs: float, t_start: float) -> None:
        self.col, self.limit, self.shown_limit, self.max_run = col, limit, shown_limit, max_run
        self.fs, self.t_start = fs, t_start
        self.held = np.empty(0)
        self.n = 0  # samples pushed
        self.out = 0  # samples returned
        self.last_good: float | None = None
        self.n_bad = self.n_beyond = self.n_runs = 0

    def _reject_run(self, start: int, length: int) -> None:
        raise UserInputError(
            f"column '{self.col}' has {length} bad samples (non-finite or beyond {self.shown_limit}) in a row "
            f"from t={self.t_start + start / self.fs:.4f} s (sample {start}); at most {self.max_run} are interpolated"
        )

    def push(self, x: np.ndarray, final: bool = False) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        finite = np.isfinite(x)
        beyond = finite & (np.abs(np.where(finite, x, 0.0)) > self.limit)
        self.n_beyond += int(beyond.sum())
        new_bad = ~finite | beyond
        self.n_bad += int(new_bad.sum())
        self.n += len(x)
        y = np.concatenate((self.held, x))
        bad = np.concatenate((np.ones(len(self.held), dtype=bool), new_bad))
        if not bad.any():
            self.held = np.empty(0)
            self.last_good = float(y[-1]) if len(y) else self.last_good
            self.out += len(y)
            return y
        edges = np.diff(np.concatenate(([0], bad.astype(np.int8), [0])))
        starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
        keep = len(y)
        if not final and ends[-1] == len(y):
            keep = starts[-1]  # an open run: settle it with the next block
            if ends[-1] - starts[-1] > self.max_run:
                self._reject_run(self.out + starts[-1], ends[-1] - starts[-1])
            starts, ends = starts[:-1], ends[:-1]
        y = y.copy()
        for a, b in zip(starts, ends):
            if b - a > self.max_run:
                self._reject_run(self.out + a, b - a)
            left = y[a - 1] if a > 0 else self.last_good
            right = y[b] if b < len(y) else None
            if left is None and right is None:
                raise UserInputError(f"column '{self.col}' has no valid sample")
            left = right if left is None else left
            right = left if right is None else right
            y[a:b] = left + (right - left) * np.arange(1, b - a + 1) / (b - a + 1)
            self.n_runs += 1
        self.held = y[keep:].copy() if keep < len(y) else np.empty(0)
        settled = y[:keep]
        if len(settled):
            self.last_good = float(settled[-1])
        self.out += len(settled)
        return settled

    def finish(self, notes: list[str]) -> np.ndarray:
        rest = self.push(np.empty(0), final=True) if len(self.held) else np.empty(0)
        if self.n_bad and self.n_bad > MAX_NAN_FRACTION * self.n:
            raise UserInputError(
                f"column '{self.col}' has {self.n_bad} bad samples (non-finite or beyond {self.shown_limit}, "
                f"{self.n_bad / self.n:.1%}), more than {MAX_NAN_FRACTION:.0%}"
            )
        if self.n_bad:
            beyond = f" ({self.n_beyond} beyond {self.shown_limit}, physically impossible)" if self.n_beyond else ""
            what = "non-finite samples" if not self.n_beyond else "bad samples"
            notes.append(f"{self.col}: {self.n_bad} {what}{beyond} in {self.n_runs} run(s) filled by linear interpolation")
        return rest


def _same_unit(a: str, b: str, table: dict[str, float]) -> bool:
    a, b = a.lower(), b.lower()
    return table[a] == table[b] and (a == "counts") == (b == "counts")


def _unit(col: str, role: str, flag: str | None, table: dict[str, float], param: str, shown: str, notes: list[str]) -> str:
    """The unit (a key of ``table``) of column ``col`` used as ``role``; ``param`` is the CLI flag."""
    base, unit = _split_unit(col)
    if unit is None and flag is None:
        raise UserInputError(
            f"{role} column '{col}' has no unit; name it like '{base}_{'mv' if role == 'sEMG' else 'n'}' or pass {param}"
        )
    if unit is not None and unit.lower() not in table:
        if flag is None or unit.lower() in _KNOWN_UNITS:
            raise UserInputError(f"unknown {role} unit {unit!r} in column '{col}' (use {shown})")
        notes.append(f"{col}: unit {unit!r} not understood, taken as {flag} ({param})")
        unit = None
    if unit is not None and flag is not None and not _same_unit(unit, flag, table):
        raise UserInputError(f"column '{col}' is labelled {unit} but {param} {flag}")
    return (flag or unit).lower()


# ---------------------------------------------------------------- public API


@dataclass
class RecordingBlock:
    """``n`` consecutive samples of a recording: ``start`` is the index of the first, ``emg``
    (n, k) V, ``force`` (n,) N or None, ``extra`` as in :class:`Recording`."""

    start: int
    emg: np.ndarray
    force: np.ndarray | None
    extra: dict[str, np.ndarray]


@dataclass
class _Column:
    block: _Block
    j: int
    role: str  # "sEMG", "force" or "extra"
    scale: float
    filler: _GapFiller | None
    unit: str


@dataclass
class RecordingReader:
    """A checked recording, read block by block (:meth:`blocks`) with memory bounded by the block.

    ``fs_hz``, ``n_samples``, ``emg_names`` and ``emg_unit`` are known on opening; ``notes``
    collects what the loader repaired or assumed, complete once :meth:`blocks` has run to the end
    (a repair rule broken late in the file raises there).
    """

    fs_hz: float
    n_samples: int
    emg_names: list[str]
    emg_unit: str
    has_force: bool
    source: str
    notes: list[str]
    _blocks: Callable[[int], Iterator[RecordingBlock]]

    @property
    def duration_s(self) -> float:
        return self.n_samples / self.fs_hz

    def blocks(self, rows: int = BLOCK_SAMPLES) -> Iterator[RecordingBlock]:
        """The recording in consecutive blocks of at most ``rows`` samples."""
        return self._blocks(max(int(rows), 1))

    def read(self) -> Recording:
        """The whole recording in memory."""
        parts = list(self.blocks(max(self.n_samples, 1)))
        emg = np.concatenate([p.emg for p in parts]) if parts else np.empty((0, len(self.emg_names)))
        force = np.concatenate([p.force for p in parts]) if self.has_force else None
        extra = {k: np.concatenate([p.extra[k] for p in parts]) for k in (parts[0].extra if parts else {})}
        return Recording(fs_hz=self.fs_hz, t=np.arange(len(emg)) / self.fs_hz, emg=np.ascontiguousarray(emg),
                         emg_names=self.emg_names, force=force, source=self.source, extra=extra, notes=self.notes,
                         emg_unit=self.emg_unit)


def _open_blocks(path: Path, time_col: str | None, no_time: bool, notes: list[str]) -> list[_Block]:
    ext = path.suffix.lower()
    if ext in TEXT_EXT:
        lay = _sniff_text(path)
        return [_table_block(path, lay.names, _text_reader(path, lay), lay.declared)]
    if ext in PARQUET_EXT:
        return [_parquet_block(path)]
    if ext in C3D_EXT or ext in XDF_EXT or path.name.lower().endswith(".xdf.gz"):
        if time_col is not None:
            raise UserInputError(f"--time-col does not apply to {ext} files (their streams carry their own clock)")
        return [_c3d_block(path)] if ext in C3D_EXT else _read_xdf(path, notes)
    raise UserInputError(
        f"unknown recording format {ext or path.name!r} (use {', '.join(TEXT_EXT + PARQUET_EXT + XDF_EXT + C3D_EXT)})"
    )


def open_recording(
    path: str | Path,
    emg: list[str],
    force: str | list[str] | None = None,
    fs_hz: float | None = None,
    time_col: str | None = None,
    emg_unit: str | None = None,
    force_unit: str | None = None,
    min_duration_s: float = 0.0,
    max_nan_run: int = 3,
    no_time: bool = False,
    extras: bool = True,
) -> RecordingReader:
    """Check a recording and prepare to read sEMG columns ``emg`` (and the ``force`` column)
    block by block from a CSV/TSV/TXT, Parquet, XDF or C3D file. ``force`` may list several
    force columns; the blocks' ``force`` is then (n, m) instead of (n,).

    Columns are named as in the file, with or without their unit suffix (``biceps`` finds
    ``biceps_mv``), case-insensitively if unambiguous; in XDF they are the channel labels
    (``'Stream/label'`` when a label is in several streams). The stream or table holding
    ``emg[0]`` sets the time grid; channels of other XDF streams are linearly interpolated onto
    its timestamps, and the recording is cut to the span all used streams cover.
    ``fs_hz`` (``--fs-hz``) is needed only when there are no timestamps and no rate in the header;
    ``time_col`` names the time column, ``no_time`` ignores it. ``emg_unit`` ("V", "mV", "uV",
    "counts") and ``force_unit`` ("N", "kN") apply to columns without a unit in their name.
    ``min_duration_s`` in s; ``max_nan_run`` in samples; ``extras`` also reads the table's other
    numeric columns. See the module docstring for the rules on bad input.
    """
    path = Path(path)
    if not path.is_file():
        raise UserInputError(f"no such recording file: {path}")
    emg = [emg] if isinstance(emg, str) else list(emg)
    if not emg:
        raise UserInputError("no sEMG column given (--emg)")
    emg_flag = _check_flag(emg_unit, _EMG_UNITS, "--emg-unit", _EMG_SHOWN)
    force_flag = _check_flag(force_unit, _FORCE_UNITS, "--force-unit", _FORCE_SHOWN)
    if fs_hz is not None and not (np.isfinite(fs_hz) and fs_hz > 0):
        raise UserInputError(f"--fs-hz must be a positive number of Hz, got {fs_hz:g}")
    if time_col is not None and no_time:
        raise UserInputError("--time-col and --no-time contradict each other")

    notes: list[str] = []
    blocks = _open_blocks(path, time_col, no_time, notes)
    first_block, first_j = _find(blocks, emg[0], "emg", "--emg")
    if not first_block.is_xdf:
        _choose_time(first_block, time_col, no_time, first_j)
    used = [(_find(blocks, nm, "emg", "--emg"), "sEMG") for nm in emg]
    forces = [] if force is None else [force] if isinstance(force, str) else list(force)
    used += [(_find(blocks, f, "force", "--force"), "force") for f in forces]
    seen: set[tuple[int, int]] = set()
    for (b, j), _ in used:
        if (id(b), j) in seen:
            raise UserInputError(f"column '{b.names[j]}' is asked for twice")
        seen.add((id(b), j))
    ref = used[0][0][0]
    if no_time and ref.is_xdf:
        notes.append("--no-time ignored: XDF streams carry their own clock")

    # first pass: the reference clock (a table's time column is read on its own, in blocks)
    grid = None
    if ref.t is not None:
        n_all = len(ref.t)
    elif ref.time_idx is not None:
        grid = _GridFit(ref.name)
        for (tcol,) in ref.read([ref.time_idx], BLOCK_SAMPLES):
            grid.add(_to_float(tcol, ref.names[ref.time_idx], grid.n) * _time_scale(ref))
        n_all = grid.n
    else:
        n_all = sum(len(c) for (c,) in ref.read([used[0][0][1]], BLOCK_SAMPLES))
    fs = _reference_rate(ref, grid, fs_hz, notes)
    if fs < MIN_FS_HZ:
        hint = " (is the time column in ms? name it time_ms)" if grid is not None and fs < 10 else ""
        raise UserInputError(f"sampling rate {fs:g} Hz is below the {MIN_FS_HZ:g} Hz needed{hint}")

    t_abs = ref.t if ref.t is not None else None
    first, n = 0, n_all
    if ref.t is not None:
        keep = np.ones(n_all, dtype=bool)
        for b in {id(b): b for (b, _), _ in used}.values():
            if b is not ref:
                _uniform_rate(b.t, b.name)
                eps = 1e-3 / fs  # timestamps of two streams meeting at an edge differ by rounding
                keep &= (t_abs >= b.t[0] - eps) & (t_abs <= b.t[-1] + eps)
        first, n = int(np.argmax(keep)), int(keep.sum())
        if n < n_all:
            notes.append(f"cut to the {n / fs:.3f} s from t={first / fs:.3f} s that all used streams cover")
    if n < 2 or n / fs < min_duration_s:
        raise UserInputError(
            f"recording is {n / fs:.3f} s long ({n} samples at {fs:g} Hz); at least {max(min_duration_s, 2 / fs):g} s is needed"
        )

    columns: list[_Column] = []
    for (b, j), role in used:
        name = b.names[j]
        if role == "sEMG":
            unit = _unit(name, role, emg_flag, _EMG_UNITS, "--emg-unit", _EMG_SHOWN, notes)
            scale = _EMG_UNITS[unit]
            limit, shown = (COUNTS_RANGE, "±2^31 counts") if unit == "counts" else (EMG_RANGE_V / scale, f"±{EMG_RANGE_V:g} V")
        else:
            unit = _unit(name, role, force_flag, _FORCE_UNITS, "--force-unit", _FORCE_SHOWN, notes)
            scale = _FORCE_UNITS[unit]
            limit, shown = FORCE_RANGE_N / scale, f"±{FORCE_RANGE_N:g} N"
        b_fs = fs if b is ref else _uniform_rate(b.t, b.name)
        t_start = 0.0 if b is ref else float(b.t[0] - t_abs[first])
        columns.append(_Column(b, j, role, scale, _GapFiller(name, limit, shown, max_nan_run, b_fs, t_start), unit))
    counts = [c.unit == "counts" for c in columns if c.role == "sEMG"]
    if any(counts) and not all(counts):
        raise UserInputError("sEMG columns mix volts and ADC counts")
    if all(counts):
        notes.append("sEMG in raw ADC counts, not volts: good for onset/shape analysis only")
    names = [_split_unit(b.names[j])[0] for (b, j), _ in used[: len(emg)]]
    if len(set(names)) < len(names):
        raise UserInputError(f"sEMG channel names repeat: {', '.join(names)}")
    if extras:
        columns += [_Column(ref, j, "extra", 1.0, None, "") for j in range(len(ref.names))
                    if (id(ref), j) not in seen and j != ref.time_idx]

    ref_cols = [c for c in columns if c.block is ref]
    other_cols = [c for c in columns if c.block is not ref]
    sig_cols = [c for c in columns if c.role != "extra"]

    def gen(rows: int) -> Iterator[RecordingBlock]:
        # streams other than the reference (XDF only, in memory): repaired whole, then interpolated
        interp = {}
        for c in other_cols:
            (raw,) = next(c.block.read([c.j], len(c.block.t)))
            x = np.concatenate((c.filler.push(_to_float(raw, c.block.names[c.j])), c.filler.finish(notes))) * c.scale
            if np.array_equal(c.block.t, t_abs):  # another stream on the same clock
                interp[id(c)] = x[first:first + n]
                continue
            notes.append(f"{c.block.names[c.j]}: from stream {c.block.name}, linearly interpolated onto the "
                         f"{ref.name} timestamps")
            interp[id(c)] = np.interp(t_abs[first:first + n], c.block.t, x)
        pending = {id(c): np.empty(0) for c in ref_cols}  # settled samples not yet yielded
        extra_ok: dict[int, bool] = {}
        out = 0

        def emit(final: bool) -> Iterator[RecordingBlock]:
            nonlocal out
            m = min(len(v) for v in pending.values())
            if m == 0 or (not final and m < rows // 2):
                return
            take = {k: v[:m] for k, v in pending.items()}
            for k in pending:
                pending[k] = pending[k][m:]
            val = {id(c): take[id(c)] if id(c) in take else interp[id(c)][out:out + m] for c in sig_cols}
            fvals = [val[id(c)] for c in sig_cols if c.role == "force"]
            f = None if not fvals else fvals[0] if isinstance(force, str) else np.column_stack(fvals)
            extra = {c.block.names[c.j]: take[id(c)] for c in ref_cols if c.role == "extra" and extra_ok[id(c)]}
            yield RecordingBlock(out, np.column_stack([val[id(c)] for c in sig_cols if c.role == "sEMG"]), f, extra)
            out += m

        done = 0  # reference samples read
        read_cols = [c.j for c in ref_cols] + ([ref.time_idx] if grid is not None else [])
        for arrays in ref.read(read_cols, rows):
            m = len(arrays[0])
            if grid is not None:
                grid.check(_to_float(arrays[-1], ref.names[ref.time_idx], done) * _time_scale(ref), done)
            lo, hi = min(max(first - done, 0), m), max(min(first + n - done, m), 0)
            for k, c in enumerate(ref_cols):
                raw = arrays[k][lo:hi] if hi > lo else arrays[k][:0]
                if c.role == "extra":
                    if id(c) not in extra_ok:
                        try:
                            _to_float(raw, c.block.names[c.j])
                            extra_ok[id(c)] = True
                        except UserInputError:
                            extra_ok[id(c)] = False  # a text column: not a signal
                    x = (pd.to_numeric(pd.Series(raw), errors="coerce").to_numpy(np.float64)
                         if extra_ok[id(c)] else np.empty(len(raw)))
                else:
                    x = c.filler.push(_to_float(raw, c.block.names[c.j], done + lo)) * c.scale
                pending[id(c)] = np.concatenate((pending[id(c)], x))
            done += m
            yield from emit(False)
        for c in ref_cols:
            if c.filler is not None:
                pending[id(c)] = np.concatenate((pending[id(c)], c.filler.finish(notes) * c.scale))
        yield from emit(True)

    return RecordingReader(fs_hz=fs, n_samples=n, emg_names=names, emg_unit="counts" if all(counts) else "V",
                           has_force=bool(forces), source=str(path), notes=notes, _blocks=gen)


def _reference_rate(ref: _Block, grid: _GridFit | None, fs_hz: float | None, notes: list[str]) -> float:
    if ref.t is None and grid is None:
        if fs_hz is None and ref.declared_fs is None:
            raise UserInputError(
                f"{ref.name} has no time column (looked for {', '.join(_TIME_NAMES)}, X[s]) and no sampling rate in "
                "its header; pass --fs-hz or --time-col"
            )
        if fs_hz is not None and ref.declared_fs is not None and abs(fs_hz - ref.declared_fs) > RATE_TOL * fs_hz:
            notes.append(f"rate {fs_hz:g} Hz given overrides the {ref.declared_fs:g} Hz in the file header")
        return float(fs_hz if fs_hz is not None else ref.declared_fs)
    measured = _uniform_rate(ref.t, ref.name) if ref.t is not None else grid.rate
    for what, fs in (("declared", ref.declared_fs), ("given", fs_hz)):
        if fs is not None and abs(fs - measured) > RATE_TOL * fs:
            raise UserInputError(
                f"{what} rate {fs:g} Hz disagrees with the {measured:.6g} Hz of the timestamps in {ref.name}"
                + (" (pass --no-time to ignore the time column)" if what == "given" and grid is not None else "")
            )
    return _snap(ref.declared_fs if ref.declared_fs is not None else measured)


def load_recording(path: str | Path, emg: list[str], force: str | list[str] | None = None, **options) -> Recording:
    """Load sEMG columns ``emg`` (and the ``force`` column) of a recording into memory; ``options``
    are :func:`open_recording`'s (``fs_hz``, ``time_col``, ``no_time``, ``emg_unit``, ``force_unit``,
    ``min_duration_s``, ``max_nan_run``, ``extras``)."""
    return open_recording(path, emg, force, **options).read()


def save_recording(rec: Recording, path: str | Path) -> None:
    """Write ``rec`` as CSV/TSV, Parquet or XDF (by extension) with units in the names, atomically.

    Tables get columns ``time_s``, ``<name>_v`` (``<name>_counts``), ``force_n`` and the
    extras; XDF gets an EMG stream (the sEMG channels, unit V, then the extras) and, with force,
    a Force stream (channel ``force``, unit N) on the same timestamps.
    """
    path = Path(path)
    ext = path.suffix.lower()
    if ext not in XDF_EXT + TEXT_EXT + PARQUET_EXT:
        raise UserInputError(f"cannot save to {ext or path.name!r} (use .csv, .tsv, .txt, .parquet, .pq or .xdf)")
    u = "counts" if rec.emg_unit == "counts" else "v"
    if ext in XDF_EXT:
        labels = list(rec.emg_names) + list(rec.extra)
        streams = [
            XdfStream(
                name="EMG",
                type="EMG",
                channel_labels=labels,
                channel_units=[u if u == "counts" else "V"] * len(rec.emg_names) + [""] * len(rec.extra),
                time_series=np.column_stack([rec.emg, *rec.extra.values()]),
                time_stamps=rec.t,
                nominal_srate=rec.fs_hz,
                channel_format="double64",
            )
        ]
        if rec.force is not None:
            streams.append(
                XdfStream("Force", "Force", ["force"], rec.force[:, None], rec.t, rec.fs_hz, ["N"], "double64")
            )
        write_xdf(path, streams)
        return
    cols = {"time_s": rec.t}
    cols.update({f"{nm}_{u}": rec.emg[:, j] for j, nm in enumerate(rec.emg_names)})
    if rec.force is not None:
        cols["force_n"] = rec.force
    for k, v in rec.extra.items():
        if k in cols:
            raise ValueError(f"extra column {k!r} clashes with a signal column")
        cols[k] = v
    df = pd.DataFrame(cols)
    with atomic_path(path) as tmp:
        if ext in TEXT_EXT:
            df.to_csv(tmp, index=False, sep="," if ext == ".csv" else "\t")
        else:
            df.to_parquet(tmp, index=False)
