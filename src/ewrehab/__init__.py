"""ewrehab: intention fusion and compliant control for an elbow-wrist rehabilitation robot.

The package mirrors the signal pipeline; imports point one way, down it:
``sensing`` -> ``fusion`` -> (later) ``control`` -> ``runtime``; ``subject`` simulates
the person; ``experiments`` and ``cli`` sit on top.
"""

from pathlib import Path

from ._numba_cache import configure as _configure_numba_cache

__version__ = "0.1.0"

# before any kernel module is imported: compiled kernels are cached per version and source hash
NUMBA_CACHE_DIR = _configure_numba_cache(Path(__file__).resolve().parent, __version__)
