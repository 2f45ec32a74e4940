"""ewrehab: intention fusion and compliant control for an elbow-wrist rehabilitation robot.

The public Python API (see ``docs/python-api.md``); everything is imported on first use, so
``import ewrehab`` stays quick:

- :func:`load_recording` / :func:`open_recording`: a CSV/TSV/TXT, Parquet, XDF or C3D recording
  in SI units on a uniform grid (:class:`Recording`), whole or block by block;
- :func:`calibrate`: one Eq 16 sEMG RMS -> force model per channel (:class:`Calibration`);
- :func:`fuse`: the intention chain over a recording, in blocks, against the force alone
  (:class:`FuseResult`, one :class:`ChannelResult` per fused channel);
- :class:`IntentionChain`, :class:`ChainConfig`, :class:`FusedChannel`, :class:`ChainOutput`:
  the streaming chain the robot runs, for your own loop;
- :class:`QuadraticForceModel` (Eq 16) and :class:`UserInputError` (every bad-input error).

The package mirrors the signal pipeline; imports point one way, down it:
``sensing`` -> ``fusion`` -> ``control`` -> ``runtime``; ``subject`` simulates the person;
``experiments``, ``offline`` and ``cli`` sit on top.
"""

from __future__ import annotations

import importlib
from pathlib import Path

from ._numba_cache import configure as _configure_numba_cache

__version__ = "0.1.0"

# before any kernel module is imported: compiled kernels are cached per version and source hash
NUMBA_CACHE_DIR = _configure_numba_cache(Path(__file__).resolve().parent, __version__)

_API = {
    "load_recording": "io.recordings", "open_recording": "io.recordings", "Recording": "io.recordings",
    "calibrate": "offline", "fuse": "offline", "Calibration": "offline", "FuseResult": "offline",
    "ChannelResult": "offline",
    "IntentionChain": "fusion.chain", "ChainConfig": "fusion.chain", "FusedChannel": "fusion.chain",
    "ChainOutput": "fusion.chain",
    "QuadraticForceModel": "sensing.emg_force", "UserInputError": "errors",
}  # fmt: skip
__all__ = sorted(_API) + ["__version__"]


def __getattr__(name: str):
    if name in _API:
        value = getattr(importlib.import_module(f".{_API[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'ewrehab' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_API))
