"""Load and save recordings of sEMG (and handle force) from CSV/TSV/TXT, Parquet and XDF files.

Everything leaves here in SI units on a uniform time grid: ``t`` in s from 0, sEMG in V,
force in N (see :class:`Recording`). Units come from the column names (``biceps_mv``,
``Biceps (mV)``, ``force_n``, ``time_ms``; XDF: the channel ``unit`` in the stream header) or
from the ``emg_unit`` / ``force_unit`` arguments. Rules for bad input (each raises
:class:`~ewrehab.errors.UserInputError` with a one-line message):

- time must be finite and strictly increasing, and every sample within 25 % of a sample
  period of the fitted uniform grid (small clock jitter is accepted and replaced by the grid;
  dropped samples or gaps are rejected, nothing is resampled);
- the rate is the declared one (XDF ``nominal_srate``, a text header's "Sampling Rate") or the
  one fitted to the timestamps; ``fs_hz`` and a declared rate must agree with the timestamps
  within 0.5 %; with no timestamps the rate is ``fs_hz``, else the header's; below 500 Hz is
  rejected;
- non-finite values in a used column: runs of at most ``max_nan_run`` samples, together at
  most 1 % of the column, are filled by linear interpolation (said in ``Recording.notes``);
  anything more is rejected;
- a used column without a unit, with an unknown unit, or whose unit contradicts the argument
  is rejected (``emg_unit="counts"`` accepts raw ADC counts: not volts, only for onset/shape
  analysis; ``Recording.emg_unit`` then says "counts").
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import UserInputError
from .xdf_write import XdfStream, write_xdf

MIN_FS_HZ = 500.0
JITTER_TOL = 0.25  # largest allowed distance of a timestamp from the uniform grid, in sample periods
RATE_TOL = 0.005  # largest allowed relative disagreement between declared/given and measured rates
MAX_NAN_FRACTION = 0.01

TEXT_EXT = (".csv", ".tsv", ".txt")
PARQUET_EXT = (".parquet", ".pq")
XDF_EXT = (".xdf", ".xdfz")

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

_PAREN_UNIT = re.compile(r"^(.*\S)\s*[(\[]\s*([^()\[\]]*?)\s*[)\]]$")
_SUFFIX_UNIT = re.compile(r"^(.+?)_([A-Za-zµμ]+)$")
_CHANNEL_LINE = re.compile(r"^\s*channel\s+\d+\s*:\s*'([^']*)'.*?engineering units:\s*([^,]+)", re.I)
_LABELS_LINE = re.compile(r"^labels?\s*:?=?\s*(.+)$", re.I)
_RATE_LINE = re.compile(r"sampling\s*rate[^:=\d]*[:=]+\s*\"?\s*(\d+(?:\.\d*)?)", re.I)


@dataclass
class Recording:
    """A recording on a uniform grid: ``fs_hz`` Hz, ``t`` (n,) s from 0, ``emg`` (n, k) V,
    ``force`` (n,) N or None.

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
        if self.force is not None and self.force.shape != (n,):
            raise ValueError(f"force has shape {self.force.shape}, expected ({n},)")

    @property
    def duration_s(self) -> float:
        """Length in s (number of samples / rate)."""
        return len(self.t) / self.fs_hz


@dataclass
class _Block:
    """Columns sharing one clock: a whole table, or one XDF stream."""

    name: str
    kind: str  # XDF stream type in lower case, "" for tables
    cols: list[tuple[str, np.ndarray]]
    t: np.ndarray | None = None  # s, as in the file
    declared_fs: float | None = None
    is_xdf: bool = False


def _one_line(e: object) -> str:
    return " ".join(str(e).split())


def _split_unit(name: str) -> tuple[str, str | None]:
    """``'Biceps (mV)'`` -> ``('Biceps', 'mV')``; ``'biceps_mv'`` -> ``('biceps', 'mv')``; ``'emg_left'`` -> no unit."""
    m = _PAREN_UNIT.match(name)
    if m:
        return m.group(1), (m.group(2) or None)
    m = _SUFFIX_UNIT.match(name)
    if m and m.group(2).lower() in _KNOWN_UNITS:
        return m.group(1), m.group(2)
    return name, None


def _check_flag(value: str | None, table: dict[str, float], what: str, shown: str) -> str | None:
    if value is None:
        return None
    if value.strip().lower() not in table:
        raise UserInputError(f"unknown {what} {value!r} (use {shown})")
    return value.strip()


def _to_float(values: np.ndarray, col: str) -> np.ndarray:
    a = np.asarray(values)
    if a.dtype.kind in "biuf":
        return a.astype(np.float64)
    if a.dtype.kind == "m":
        return a.astype("timedelta64[ns]").astype(np.int64) * 1e-9
    if a.dtype.kind == "M":
        ns = a.astype("datetime64[ns]").astype(np.int64)
        return (ns - ns[0]) * 1e-9
    s = pd.to_numeric(pd.Series(a, dtype=object), errors="coerce").to_numpy(dtype=np.float64)
    bad = np.flatnonzero(np.isnan(s) & ~pd.isna(pd.Series(a, dtype=object)).to_numpy())
    if bad.size:
        raise UserInputError(f"column '{col}' is not numeric: {str(a[bad[0]])[:30]!r} at sample {bad[0]}")
    return s


# ---------------------------------------------------------------- text tables


def _split(line: str, delim: str | None) -> list[str]:
    return line.split() if delim is None else line.split(delim)


def _is_number(field: str) -> bool:
    try:
        float(field)
    except ValueError:
        return False
    return True


def _is_number_row(line: str, delim: str | None, nf: int) -> bool:
    """A data row: ``nf`` fields, mostly numbers (a text column such as a phase label may remain)."""
    fields = [f.strip() for f in _split(line, delim)]
    filled = [f for f in fields if f]
    return len(fields) == nf and (not filled or 2 * sum(map(_is_number, filled)) > len(filled))


def _read_text(path: Path) -> tuple[list[tuple[str, np.ndarray]], float | None]:
    """Sniff and read a delimited text table: '#' comment lines and a free preamble (as in the
    UCI lower-limb files) may precede an optional header row and the numeric rows."""
    with open(path, encoding="utf-8", errors="replace", newline="") as f:
        head = f.read(1 << 16)
        truncated = bool(f.read(1))
    lines = re.split(r"\r\n|\n|\r", head)
    if truncated or (lines and not lines[-1]):
        lines = lines[:-1]  # a cut-off or empty last line
    kind = ["blank" if not ln.strip() else "comment" if ln.lstrip().startswith("#") else "row" for ln in lines]
    rows = [i for i, k in enumerate(kind) if k == "row"]
    if not rows:
        raise UserInputError(f"{path.name} has no data rows")
    sample = [lines[i] for i in rows[-50:]]
    delim = next(
        (d for d in ("\t", ";", ",", "|") if len({ln.count(d) for ln in sample}) == 1 and d in sample[0]), None
    )
    nf = len(_split(sample[-1], delim))
    if delim is None and len({len(ln.split()) for ln in sample}) != 1:
        raise UserInputError(f"cannot tell the column layout of {path.name}: rows have different numbers of fields")
    start = None
    for i in reversed(rows):
        if not _is_number_row(lines[i], delim, nf):
            break
        start = i
    if start is None:
        raise UserInputError(f"{path.name}: the last line is not a row of {nf} values, mostly numbers")

    def fields(i: int) -> list[str] | None:
        if i >= 0 and kind[i] == "row" and len(_split(lines[i], delim)) == nf:
            return [f.strip().strip('"').strip() for f in _split(lines[i], delim)]
        return None

    header = fields(start - 1)
    pre_end = start - 1 if header else start
    if header and nf > 1 and fields(start - 2) and not _is_number_row(lines[start - 2], delim, nf):
        names_row = fields(start - 2)  # a names row above a units row
        header = [f"{a} ({b})" if b else a for a, b in zip(names_row, header)]
        pre_end = start - 2
    if any(kind[i] == "row" and _is_number_row(lines[i], delim, nf) for i in range(pre_end)):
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

    try:
        df = pd.read_csv(
            path, sep=r"\s+" if delim is None else delim, header=None, skiprows=start, skipinitialspace=True
        )
    except (ValueError, pd.errors.ParserError) as e:
        raise UserInputError(f"cannot parse {path.name}: {_one_line(e)}") from e
    if df.shape[1] != nf:
        raise UserInputError(f"cannot parse {path.name}: expected {nf} columns, found {df.shape[1]}")
    return [(names[j], df.iloc[:, j].to_numpy()) for j in range(nf)], declared


def _read_parquet(path: Path) -> list[tuple[str, np.ndarray]]:
    try:
        df = pd.read_parquet(path)
    except Exception as e:  # pyarrow raises many types for a bad file
        raise UserInputError(f"cannot read Parquet file {path.name}: {_one_line(e)}") from e
    return [(str(c), df[c].to_numpy()) for c in df.columns]


def _table_block(path: Path, cols, declared: float | None, time_col: str | None) -> _Block:
    block = _Block(name=path.name, kind="", cols=cols, declared_fs=declared)
    if time_col is not None:
        j = _find([block], time_col, "")[1]
    else:
        hits = [
            j
            for j, (c, _) in enumerate(cols)
            if _split_unit(c)[0].lower() in _TIME_NAMES and (_split_unit(c)[1] or "s").lower() in _TIME_UNITS
        ]
        if len(hits) > 1:
            raise UserInputError(f"several time columns in {path.name} ({', '.join(cols[j][0] for j in hits)}); pass time_col")
        if not hits:
            return block
        j = hits[0]
    name, values = cols[j]
    unit = (_split_unit(name)[1] or "s").lower()
    if unit not in _TIME_UNITS:
        raise UserInputError(f"unknown time unit {unit!r} in column '{name}' (use {_TIME_SHOWN})")
    block.t = _to_float(values, name) * _TIME_UNITS[unit]
    block.cols = cols[:j] + cols[j + 1 :]
    block.name = f"{path.name} (time column '{name}')"
    return block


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


def _read_xdf(path: Path) -> list[_Block]:
    import pyxdf

    log = logging.getLogger("pyxdf.pyxdf")
    level = log.level
    log.setLevel(logging.ERROR)  # pyxdf warns about things checked here with clearer messages
    try:
        streams, _ = pyxdf.load_xdf(str(path))
    except Exception as e:  # pyxdf raises bare Exception/IOError for unreadable files
        raise UserInputError(f"cannot read XDF file {path.name}: {_one_line(e)}") from e
    finally:
        log.setLevel(level)
    blocks = []
    for s in streams:
        info = s["info"]
        if info["channel_format"][0] == "string" or len(s["time_stamps"]) == 0:
            continue
        x = np.asarray(s["time_series"], dtype=np.float64)
        name = info["name"][0] or f"stream {info['stream_id']}"
        labels, units = _xdf_channels(info, x.shape[1])
        cols = [
            ((lab or f"{name}_{j + 1}") + (f" ({u})" if u else ""), x[:, j])
            for j, (lab, u) in enumerate(zip(labels, units))
        ]
        nominal = float(info["nominal_srate"][0])
        blocks.append(
            _Block(
                name=name,
                kind=(info["type"][0] or "").lower(),
                cols=cols,
                t=np.asarray(s["time_stamps"], dtype=np.float64),
                declared_fs=nominal if nominal > 0 else None,
                is_xdf=True,
            )
        )
    if not blocks:
        raise UserInputError(f"{path.name} has no numeric stream with samples")
    return blocks


# ---------------------------------------------------------------- checks


def _find(blocks: list[_Block], name: str, role: str) -> tuple[_Block, int]:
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
        hits = [(b, j) for b in scope for j, (c, _) in enumerate(b.cols) if rule(c)]
        if hits:
            break
    if len(hits) > 1 and role:
        hits = [h for h in hits if role in h[0].kind] or hits
    if len(hits) > 1:
        found = ", ".join(f"'{b.cols[j][0]}' in {b.name}" for b, j in hits)
        raise UserInputError(f"column '{name}' is ambiguous: {found} (XDF: write it as 'Stream/label')")
    if not hits:
        avail = "; ".join(
            f"{b.name}: " + (", ".join(c for c, _ in b.cols[:30]) + (" ..." if len(b.cols) > 30 else "") or "-")
            for b in blocks
        )
        raise UserInputError(f"no column '{name}'; available in {avail}")
    return hits[0]


def _uniform_rate(t: np.ndarray, where: str) -> float:
    """Rate (Hz) of the least-squares uniform grid through ``t``; rejects disorder and gaps."""
    if len(t) < 2:
        raise UserInputError(f"{where} has fewer than 2 samples")
    bad = np.flatnonzero(~np.isfinite(t))
    if bad.size:
        raise UserInputError(f"time in {where} is not finite at sample {bad[0]}")
    rel = t - t[0]
    step_bad = np.flatnonzero(~(np.diff(rel) > 0))
    if step_bad.size:
        i = step_bad[0]
        raise UserInputError(
            f"time in {where} is not strictly increasing at sample {i + 1} ({rel[i]:.6g} s -> {rel[i + 1]:.6g} s from start)"
        )
    i = np.arange(len(t), dtype=np.float64)
    ic = i - i.mean()
    slope = float(np.dot(ic, rel - rel.mean()) / np.dot(ic, ic))
    resid = rel - rel.mean() - slope * ic
    w = int(np.argmax(np.abs(resid)))
    if abs(resid[w]) > JITTER_TOL * slope:
        raise UserInputError(
            f"time in {where} is not uniformly sampled: sample {w} ({rel[w]:.4f} s) is {abs(resid[w]) * 1e3:.3g} ms "
            f"off the {1 / slope:.6g} Hz grid, more than {JITTER_TOL:.0%} of a period (dropped samples or a gap? "
            "resample it, or drop the time column and give the rate)"
        )
    return 1.0 / slope


def _snap(fs: float) -> float:
    """An integer rate when within 1 ppm of one (so 1000 Hz round-trips as 1000.0)."""
    r = round(fs)
    return float(r) if r > 0 and abs(fs - r) <= 1e-6 * fs else fs


def _reference_rate(ref: _Block, fs_hz: float | None, notes: list[str]) -> float:
    if ref.t is None:
        if fs_hz is None and ref.declared_fs is None:
            raise UserInputError(
                f"{ref.name} has no time column (looked for {', '.join(_TIME_NAMES)}) and no sampling rate was "
                "given; pass --fs or time_col"
            )
        if fs_hz is not None and ref.declared_fs is not None and abs(fs_hz - ref.declared_fs) > RATE_TOL * fs_hz:
            notes.append(f"rate {fs_hz:g} Hz given overrides the {ref.declared_fs:g} Hz in the file header")
        return float(fs_hz if fs_hz is not None else ref.declared_fs)
    measured = _uniform_rate(ref.t, ref.name)
    for what, fs in (("declared", ref.declared_fs), ("given", fs_hz)):
        if fs is not None and abs(fs - measured) > RATE_TOL * fs:
            raise UserInputError(
                f"{what} rate {fs:g} Hz disagrees with the {measured:.6g} Hz of the timestamps in {ref.name}"
            )
    return _snap(ref.declared_fs if ref.declared_fs is not None else measured)


def _fill_gaps(x: np.ndarray, col: str, t_rel: np.ndarray, max_run: int, notes: list[str]) -> np.ndarray:
    """Linearly interpolate short non-finite runs of ``x`` (in place); reject long or many."""
    bad = ~np.isfinite(x)
    if not bad.any():
        return x
    edges = np.diff(np.concatenate(([0], bad.astype(np.int8), [0])))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    lengths = ends - starts
    k = int(np.argmax(lengths))
    if lengths[k] > max_run or bad.all():
        raise UserInputError(
            f"column '{col}' has {lengths[k]} non-finite samples in a row from t={t_rel[starts[k]]:.4f} s "
            f"(sample {starts[k]}); at most {max_run} are interpolated"
        )
    if bad.sum() > MAX_NAN_FRACTION * len(x):
        raise UserInputError(
            f"column '{col}' has {bad.sum()} non-finite samples ({bad.mean():.1%}), more than {MAX_NAN_FRACTION:.0%}"
        )
    idx = np.arange(len(x))
    x[bad] = np.interp(idx[bad], idx[~bad], x[~bad])
    notes.append(f"{col}: {bad.sum()} non-finite samples in {len(starts)} run(s) filled by linear interpolation")
    return x


def _same_unit(a: str, b: str, table: dict[str, float]) -> bool:
    a, b = a.lower(), b.lower()
    return table[a] == table[b] and (a == "counts") == (b == "counts")


def _unit(col: str, role: str, flag: str | None, table: dict[str, float], param: str, shown: str, notes: list[str]) -> str:
    """The unit (a key of ``table``) of column ``col`` used as ``role``."""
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
        raise UserInputError(f"column '{col}' is labelled {unit} but {param}={flag!r}")
    return (flag or unit).lower()


# ---------------------------------------------------------------- public API


def load_recording(
    path: str | Path,
    emg: list[str],
    force: str | None = None,
    fs_hz: float | None = None,
    time_col: str | None = None,
    emg_unit: str | None = None,
    force_unit: str | None = None,
    min_duration_s: float = 0.0,
    max_nan_run: int = 3,
) -> Recording:
    """Load sEMG columns ``emg`` (and the ``force`` column) from a CSV/TSV/TXT, Parquet or XDF file.

    Columns are named as in the file, with or without their unit suffix (``biceps`` finds
    ``biceps_mv``), case-insensitively if unambiguous; in XDF they are the channel labels
    (``'Stream/label'`` when a label is in several streams). The stream or table holding
    ``emg[0]`` sets the time grid; channels of other XDF streams are linearly interpolated onto
    its timestamps, and the recording is cut to the span all used streams cover.
    ``fs_hz`` is needed only when there are no timestamps and no rate in the header.
    ``emg_unit`` ("V", "mV", "uV", "counts") and ``force_unit`` ("N", "kN") apply to columns
    without a unit in their name. ``min_duration_s`` in s; ``max_nan_run`` in samples.
    See the module docstring for the rules on bad input.
    """
    path = Path(path)
    if not path.is_file():
        raise UserInputError(f"no such recording file: {path}")
    emg = [emg] if isinstance(emg, str) else list(emg)
    if not emg:
        raise UserInputError("no sEMG column given")
    emg_flag = _check_flag(emg_unit, _EMG_UNITS, "emg_unit", _EMG_SHOWN)
    force_flag = _check_flag(force_unit, _FORCE_UNITS, "force_unit", _FORCE_SHOWN)
    if fs_hz is not None and not (np.isfinite(fs_hz) and fs_hz > 0):
        raise UserInputError(f"sampling rate must be a positive number of Hz, got {fs_hz}")

    ext = path.suffix.lower()
    if ext in TEXT_EXT:
        blocks = [_table_block(path, *_read_text(path), time_col)]
    elif ext in PARQUET_EXT:
        blocks = [_table_block(path, _read_parquet(path), None, time_col)]
    elif ext in XDF_EXT or path.name.lower().endswith(".xdf.gz"):
        if time_col is not None:
            raise UserInputError("time_col does not apply to XDF files (their streams carry timestamps)")
        blocks = _read_xdf(path)
    else:
        raise UserInputError(
            f"unknown recording format {ext or path.name!r} (use {', '.join(TEXT_EXT + PARQUET_EXT + XDF_EXT)})"
        )

    used = [(_find(blocks, nm, "emg"), "sEMG") for nm in emg]
    if force is not None:
        used.append((_find(blocks, force, "force"), "force"))
    seen: set[tuple[int, int]] = set()
    for (b, j), _ in used:
        if (id(b), j) in seen:
            raise UserInputError(f"column '{b.cols[j][0]}' is asked for twice")
        seen.add((id(b), j))
    ref = used[0][0][0]

    notes: list[str] = []
    fs = _reference_rate(ref, fs_hz, notes)
    if fs < MIN_FS_HZ:
        hint = " (is the time column in ms? name it time_ms)" if ref.t is not None and fs < 10 else ""
        raise UserInputError(f"sampling rate {fs:g} Hz is below the {MIN_FS_HZ:g} Hz needed{hint}")
    n_all = len(ref.cols[0][1])
    t_abs = ref.t if ref.t is not None else np.arange(n_all) / fs

    keep = np.ones(n_all, dtype=bool)
    for b in {id(b): b for (b, _), _ in used}.values():
        if b is not ref:
            _uniform_rate(b.t, b.name)
            eps = 1e-3 / fs  # timestamps of two streams meeting at an edge differ by rounding
            keep &= (t_abs >= b.t[0] - eps) & (t_abs <= b.t[-1] + eps)
    first = int(np.argmax(keep))
    n = int(keep.sum())
    if n < n_all:
        notes.append(f"cut to the {n / fs:.3f} s from t={first / fs:.3f} s that all used streams cover")
    if n < 2 or n / fs < min_duration_s:
        raise UserInputError(
            f"recording is {n / fs:.3f} s long ({n} samples at {fs:g} Hz); at least {max(min_duration_s, 2 / fs):g} s is needed"
        )
    t0 = t_abs[first]

    def column(b: _Block, j: int, role: str) -> tuple[np.ndarray, str]:
        name, raw = b.cols[j]
        if role == "sEMG":
            unit = _unit(name, role, emg_flag, _EMG_UNITS, "emg_unit", _EMG_SHOWN, notes)
            scale = _EMG_UNITS[unit]
        else:
            unit = _unit(name, role, force_flag, _FORCE_UNITS, "force_unit", _FORCE_SHOWN, notes)
            scale = _FORCE_UNITS[unit]
        same_clock = b is ref or np.array_equal(b.t, t_abs)
        bt = t_abs if same_clock else b.t
        x = _fill_gaps(_to_float(raw, name), name, bt - t0, max_nan_run, notes) * scale
        if same_clock:
            return x[keep], unit
        notes.append(f"{name}: from stream {b.name}, linearly interpolated onto the {ref.name} timestamps")
        return np.interp(t_abs[keep], b.t, x), unit

    emg_cols, units = zip(*(column(b, j, role) for (b, j), role in used[: len(emg)]))
    counts = [u == "counts" for u in units]
    if any(counts) and not all(counts):
        raise UserInputError("sEMG columns mix volts and ADC counts")
    if all(counts):
        notes.append("sEMG in raw ADC counts, not volts: good for onset/shape analysis only")
    names = [_split_unit(b.cols[j][0])[0] for (b, j), _ in used[: len(emg)]]
    if len(set(names)) < len(names):
        raise UserInputError(f"sEMG channel names repeat: {', '.join(names)}")
    force_arr = column(*used[-1][0], "force")[0] if force is not None else None

    extra = {}
    for j, (name, raw) in enumerate(ref.cols):
        if (id(ref), j) not in seen:
            try:
                extra[name] = _to_float(raw, name)[keep]
            except UserInputError:
                continue  # a text column: not a signal
    return Recording(
        fs_hz=fs,
        t=np.arange(n) / fs,
        emg=np.ascontiguousarray(np.column_stack(emg_cols)),
        emg_names=names,
        force=force_arr,
        source=str(path),
        extra=extra,
        notes=notes,
        emg_unit="counts" if all(counts) else "V",
    )


def save_recording(rec: Recording, path: str | Path) -> None:
    """Write ``rec`` as CSV/TSV, Parquet or XDF (by extension) with units in the names.

    Tables get columns ``time_s``, ``<name>_v`` (``<name>_counts``), ``force_n`` and the
    extras; XDF gets an EMG stream (the sEMG channels, unit V, then the extras) and, with force,
    a Force stream (channel ``force``, unit N) on the same timestamps.
    """
    path = Path(path)
    ext = path.suffix.lower()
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
    if ext in TEXT_EXT:
        df.to_csv(path, index=False, sep="," if ext == ".csv" else "\t")
    elif ext in PARQUET_EXT:
        df.to_parquet(path, index=False)
    else:
        raise UserInputError(f"cannot save to {ext or path.name!r} (use .csv, .tsv, .txt, .parquet, .pq or .xdf)")
