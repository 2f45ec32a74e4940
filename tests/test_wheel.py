"""The package as a user gets it: build the sdist and wheel, install the wheel into a fresh
virtual environment in a temporary folder and run it there, away from the checkout.

Checks the metadata (SPDX licence, no deprecation warning from the build), the package data
(the MJCF model), the console entry point, and that numba caches land in the user cache folder,
never in site-packages. Installing needs the package registry (or pip's cache), so it runs in CI
(``CI`` set) or with ``EWREHAB_TEST_WHEEL=1``; ``PIP_CONSTRAINT`` pins the same versions as the suite.
"""
import json
import os
import subprocess
import sys
import tarfile
import zipfile
from pathlib import Path

import pytest

import ewrehab

REPO = Path(__file__).resolve().parents[1]
MODEL = "ewrehab/plant/models/ewrehab_arm.xml"

pytestmark = [pytest.mark.wheel,
              pytest.mark.skipif(not (os.environ.get("CI") or os.environ.get("EWREHAB_TEST_WHEEL")),
                                 reason="builds and installs the wheel: runs in CI or with EWREHAB_TEST_WHEEL=1")]


def _run(args, cwd, env, timeout=600):
    r = subprocess.run([str(a) for a in args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, f"{args}: {r.stdout}\n{r.stderr}"
    return r


def _install(tmp: Path):
    """Build, check the archives, install the wheel: (venv bin folder, working folder, environment)."""
    assert REPO not in tmp.parents and tmp not in REPO.parents
    env = {k: v for k, v in os.environ.items() if not k.startswith(("NUMBA_", "EWREHAB_", "PYTHONPATH", "VIRTUAL_ENV"))}
    r = _run([sys.executable, "-m", "build", "--outdir", tmp / "dist", REPO], cwd=tmp, env=env)
    assert "deprecat" not in (r.stdout + r.stderr).lower(), r.stdout + r.stderr
    (whl,), (sdist,) = (tmp / "dist").glob("*.whl"), (tmp / "dist").glob("*.tar.gz")
    with zipfile.ZipFile(whl) as z:
        names = set(z.namelist())
        meta = z.read(f"ewrehab-{ewrehab.__version__}.dist-info/METADATA").decode()
        entry = z.read(f"ewrehab-{ewrehab.__version__}.dist-info/entry_points.txt").decode()
    assert {MODEL, "ewrehab/py.typed", "ewrehab/_numba_cache.py",
            f"ewrehab-{ewrehab.__version__}.dist-info/licenses/LICENSE"} <= names
    assert "License-Expression: BSD-3-Clause" in meta and "ewrehab = ewrehab.cli:main" in entry
    assert not any(n.endswith((".nbi", ".nbc", ".pyc")) for n in names)
    with tarfile.open(sdist) as t:
        top = f"ewrehab-{ewrehab.__version__}/"
        assert {top + "LICENSE", top + "src/" + MODEL, top + "pyproject.toml"} <= set(t.getnames())
    venv = tmp / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", venv], cwd=tmp, env=env)
    bin_dir = venv / ("Scripts" if os.name == "nt" else "bin")
    _run([sys.executable, "-m", "pip", "--python", bin_dir / "python", "install", "-q", "--no-compile", whl], cwd=tmp, env=env)
    work = tmp / "work"
    work.mkdir()
    env["EWREHAB_NUMBA_CACHE_DIR"] = str(tmp / "numba")
    return bin_dir, work, env


def test_wheel_installed_outside_the_checkout(tmp_path):
    """One test, so that pytest-xdist builds and installs once."""
    bin_dir, work, env = _install(tmp_path)
    _version_and_package_data(bin_dir, work, env)
    _fusion_experiment(bin_dir, work, env)
    _calibrate_and_fuse_round_trip(bin_dir, work, env)


def _version_and_package_data(bin_dir, work, env):
    r = _run([bin_dir / "ewrehab", "--version"], cwd=work, env=env)
    assert r.stdout.strip() == f"ewrehab {ewrehab.__version__}"
    probe = ("import ewrehab; from ewrehab.plant.mujoco_arm import MODEL_PATH, build_mjmodel; "
             "print(ewrehab.__file__); print(MODEL_PATH); print(build_mjmodel().nu)")
    where, model, nu = _run([bin_dir / "python", "-c", probe], cwd=work, env=env).stdout.splitlines()
    site = Path(bin_dir).parent
    assert site in Path(where).parents and site in Path(model).parents and Path(model).is_file()
    assert int(nu) == 3  # the packaged MJCF compiles: three motors
    files = ("messages_en.toml", "templates/base.html", "templates/live.html", "static/console.js",
             "static/console.css", "static/vendor/uplot/uPlot.iife.min.js", "static/vendor/uplot/LICENSE")
    probe = f"import importlib.resources as r; c = r.files('ewrehab.console'); print(all((c / f).is_file() for f in {files}))"
    assert _run([bin_dir / "python", "-c", probe], cwd=work, env=env).stdout.strip() == "True"  # the console's files


def _fusion_experiment(bin_dir, work, env):
    r = _run([bin_dir / "ewrehab", "fusion", "--cycles", "15", "--json", "--out", work / "report"], cwd=work, env=env)
    s = json.loads(r.stdout)
    assert [row["gain"] for row in s["table1"]] and all(row["cycles"] > 0 for row in s["table1"])
    assert Path(s["report"]).is_file() and work / "report" in Path(s["report"]).parents


def _calibrate_and_fuse_round_trip(bin_dir, work, env):
    from ewrehab.subject.virtual import VirtualSubject

    frame = VirtualSubject(seed=5).simulate(n_cycles=12).to_frame()
    frame[["time_s", "biceps_v", "force_n"]].to_csv(work / "rec.csv", index=False)
    r = _run([bin_dir / "ewrehab", "calibrate", "rec.csv", "--emg", "biceps_v", "--force", "force_n",
              "--out", "model.json", "--json"], cwd=work, env=env)
    assert json.loads(r.stdout)["r2"] > 0.8
    r = _run([bin_dir / "ewrehab", "fuse", "rec.csv", "--model", "model.json", "--force", "force_n",
              "--out", "fused.csv", "--json"], cwd=work, env=env)
    s = json.loads(r.stdout)
    assert s["cycles"] == 12 and s["false_onsets"] == 0
    header = (work / "fused.csv").read_text().splitlines()[0]
    assert header == "time_s,force_n,emg_force_n,fused_n,intent"
    bad = subprocess.run([bin_dir / "ewrehab", "fuse", "missing.csv", "--model", "model.json"], cwd=work, env=env,
                         capture_output=True, text=True)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1 and "Traceback" not in bad.stderr
    site = Path(bin_dir).parent
    assert not any(site.rglob("*.nbi")) and any(Path(env["EWREHAB_NUMBA_CACHE_DIR"]).rglob("*.nbi"))
