"""Compiled kernels never run stale: numba's cache folder is named by every source file of the package.

A copy of the package in a temporary folder fills its cache; then ``quadratic_tick``
(sensing/emg_force.py), which ``chain_tick`` (fusion/chain.py) calls, is edited. numba keys a
cached kernel on its own file only, so with its stock keying the chain reloads the old machine
code (shown first, as the control); with ewrehab's keying the edit takes effect.
"""
import os
import shutil
import subprocess
import sys
from pathlib import Path

import ewrehab

PKG = Path(ewrehab.__file__).resolve().parent
EDIT_FROM = "    return f, clamped\n"
EDIT_TO = "    return f + 1000.0, clamped\n"

# runs the fused chain (chain_block -> chain_tick -> quadratic_tick) in a fresh interpreter;
# prints the sEMG force (N), the cache hits of chain_block and ewrehab's cache folder
PROBE = """
import sys
sys.path.insert(0, sys.argv[1])
import numpy as np
import ewrehab
from ewrehab.fusion.chain import ChainConfig, FusedChannel, IntentionChain, chain_block
from ewrehab.sensing.emg_force import QuadraticForceModel
assert ewrehab.__file__.startswith(sys.argv[1]), ewrehab.__file__
m = QuadraticForceModel("biceps")
m.coef_ = np.array([0.0, 2e4, 3e7])
chain = IntentionChain(ChainConfig(gain=0.4), [FusedChannel("f", [(0, m)])], n_emg=1)
out = chain.process_block(np.full((300, 1), 1e-3), f_measured=np.zeros((300, 1)))
print(float(out.f_emg[-1, 0]), sum(chain_block.stats.cache_hits.values()), ewrehab.NUMBA_CACHE_DIR)
"""


def _copy(root: Path) -> Path:
    shutil.copytree(PKG, root / "ewrehab", ignore=shutil.ignore_patterns("__pycache__", "*.nbi", "*.nbc"))
    return root


def _probe(root: Path, env: dict) -> tuple[float, int, str]:
    r = subprocess.run([sys.executable, "-c", PROBE, str(root)], cwd=root, env=env, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    f, hits, where = r.stdout.split()
    return float(f), int(hits), where


def _edit(root: Path, old: str, new: str) -> None:
    p = root / "ewrehab" / "sensing" / "emg_force.py"
    src = p.read_text()
    assert src.count(old) == 1
    p.write_text(src.replace(old, new))


def _env(**kw) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("NUMBA_", "EWREHAB_", "PYTHONPATH"))}
    env.update(kw)
    return env


def test_stock_numba_keying_runs_the_stale_kernel(tmp_path):
    """The control: numba's own cache (``NUMBA_CACHE_DIR``, keying switched off) misses the edit."""
    root = _copy(tmp_path / "stock")
    (root / "ewrehab" / "_numba_cache.py").write_text("def configure(package_dir, version):\n    return None\n")
    env = _env(NUMBA_CACHE_DIR=str(tmp_path / "stock_cache"))
    f0, _, _ = _probe(root, env)
    _edit(root, EDIT_FROM, EDIT_TO)
    f1, hits, _ = _probe(root, env)
    assert hits >= 1 and f1 == f0  # stale: the edited quadratic_tick is not what chain_tick runs


def test_an_edited_dependency_kernel_takes_effect(tmp_path):
    root = _copy(tmp_path / "keyed")
    cache = tmp_path / "cache"
    env = _env(EWREHAB_NUMBA_CACHE_DIR=str(cache), NUMBA_CACHE_DIR=str(tmp_path / "ignored"))
    f0, hits0, dir0 = _probe(root, env)
    assert hits0 == 0 and Path(dir0).parent == cache and any(Path(dir0).rglob("*.nbc"))
    _edit(root, EDIT_FROM, EDIT_TO)
    f1, hits1, dir1 = _probe(root, env)
    assert dir1 != dir0 and hits1 == 0  # a new source key: recompiled, nothing deleted by hand
    assert abs(f1 - (f0 + 1000.0)) < 1e-9 * abs(f1)
    _edit(root, EDIT_TO, EDIT_FROM)
    f2, hits2, dir2 = _probe(root, env)
    assert (f2, dir2) == (f0, dir0) and hits2 >= 1  # back to the first sources: their cache is used again
    assert not any((root / "ewrehab").rglob("*.nb[ic]"))  # nothing written into the package tree


def test_numba_imported_first_still_caches_in_the_keyed_folder(tmp_path):
    code = ("import numba, ewrehab; from ewrehab.sensing.emg_force import quadratic_tick; "
            "print(numba.config.CACHE_DIR == str(ewrehab.NUMBA_CACHE_DIR), quadratic_tick.stats.cache_path)")
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120,
                       env=_env(EWREHAB_NUMBA_CACHE_DIR=str(tmp_path / "c")))
    assert r.returncode == 0, r.stderr
    same, where = r.stdout.split()
    assert same == "True" and Path(where).parent.parent == tmp_path / "c"


def test_an_unwritable_cache_root_falls_back_to_the_temporary_folder(tmp_path):
    (tmp_path / "a_file").write_text("")
    env = _env(EWREHAB_NUMBA_CACHE_DIR=str(tmp_path / "a_file" / "root"), TMPDIR=str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    r = subprocess.run([sys.executable, "-c", "import ewrehab; print(ewrehab.NUMBA_CACHE_DIR)"], cwd=tmp_path,
                       env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    where = Path(r.stdout.strip())
    assert where.is_dir() and where.parent.parent == tmp_path / "tmp" and where.parent.name.startswith("ewrehab-numba-")
    assert where.name == Path(ewrehab.NUMBA_CACHE_DIR).name  # the same source key
