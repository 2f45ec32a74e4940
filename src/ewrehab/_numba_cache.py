"""Where numba caches ewrehab's compiled kernels: a folder named by the package's sources.

numba keys a cached kernel on the source of the file that defines it only, so a kernel that
calls a kernel of another module (``chain_tick`` -> ``sos_tick``), or reads a module constant
(numba freezes globals at compile time), would reload stale machine code after an edit. The
folder here is named by the version and a hash of every ``.py`` file of the package: any edit
or upgrade selects a new, empty folder and everything recompiles once.

The root is ``$EWREHAB_NUMBA_CACHE_DIR`` or the user cache folder (``~/.cache/ewrehab/numba`` on
Linux), never the install tree, which may be read-only; if it is not writable, a folder in the
temporary directory is used. Set through ``NUMBA_CACHE_DIR`` (numba reads it at each kernel's
decoration and when it reloads its config from the environment), so other numba users in the
same process cache there too, under their own source paths.
"""

from __future__ import annotations

import hashlib
import os
import sys
import tempfile
from pathlib import Path

ENV_ROOT = "EWREHAB_NUMBA_CACHE_DIR"


def source_key(package_dir: Path, version: str) -> str:
    """``<version>-<hash>``: the sha256 (16 hex digits) of the package's .py files, path and content."""
    h = hashlib.sha256()
    for p in sorted(package_dir.rglob("*.py")):
        h.update(p.relative_to(package_dir).as_posix().encode() + b"\0")
        h.update(p.read_bytes() + b"\0")
    return f"{version}-{h.hexdigest()[:16]}"


def _writable(path: Path) -> bool:
    try:
        path.mkdir(parents=True, exist_ok=True)
        tempfile.TemporaryFile(dir=path).close()
        return True
    except OSError:
        return False


def cache_root() -> Path:
    """The folder holding one cache folder per source key."""
    env = os.environ.get(ENV_ROOT)
    if env:
        return Path(env).expanduser()
    from platformdirs import user_cache_dir

    return Path(user_cache_dir("ewrehab", appauthor=False)) / "numba"


def configure(package_dir: Path, version: str) -> Path:
    """Point numba's cache at ``cache_root()/<source key>``; call before any kernel is decorated."""
    key = source_key(package_dir, version)
    path = cache_root() / key
    if not _writable(path):
        user = os.getuid() if hasattr(os, "getuid") else os.environ.get("USERNAME", "user")
        path = Path(tempfile.gettempdir()) / f"ewrehab-numba-{user}" / key
        path.mkdir(parents=True, exist_ok=True)
    os.environ["NUMBA_CACHE_DIR"] = str(path)
    config = sys.modules.get("numba.core.config")
    if config is not None:  # numba was imported first: its config has already read the environment
        config.CACHE_DIR = str(path)
    return path
