"""Run network tests inside ``../shared/bin/loopback-only`` (a fresh network namespace with only
the loopback interface), LSL with a localhost-only configuration; skip when it is absent."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
LOOPBACK_ONLY = REPO.parent / "shared" / "bin" / "loopback-only"
LSL_CONFIG = "[multicast]\nResolveScope = machine\n[lab]\nKnownPeers = {127.0.0.1}\n"


def require_loopback_only() -> Path:
    if not LOOPBACK_ONLY.exists():
        pytest.skip("../shared/bin/loopback-only is absent")
    if os.geteuid() != 0:
        pytest.skip("loopback-only needs root")
    return LOOPBACK_ONLY


def lsl_env(tmp_path: Path) -> dict[str, str]:
    cfg = tmp_path / "lsl_api.cfg"
    cfg.write_text(LSL_CONFIG)
    return {**os.environ, "LSLAPICFG": str(cfg), "EWREHAB_LOOPBACK_INNER": "1"}


def run_inner_pytest(tmp_path: Path, target: str, timeout_s: float = 420, extra_env: dict | None = None) -> subprocess.CompletedProcess:
    """``python -m pytest TARGET`` inside loopback-only with the LSL config; fails the calling test
    with the inner output when the inner run fails."""
    wrapper = require_loopback_only()
    cmd = [str(wrapper), sys.executable, "-m", "pytest", "-o", "addopts=", "-q", "-p", "no:cacheprovider", "-p", "no:xdist", "--tb=short",
           str(REPO / target)]
    r = subprocess.run(cmd, cwd=REPO, env={**lsl_env(tmp_path), **(extra_env or {})}, capture_output=True, text=True,
                       timeout=timeout_s)
    if r.returncode != 0:
        pytest.fail(f"inner run of {target} failed (rc {r.returncode}):\n{r.stdout[-6000:]}\n{r.stderr[-3000:]}")
    return r
