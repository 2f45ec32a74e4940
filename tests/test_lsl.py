"""The LSL backends against real pylsl outlets, run inside loopback-only (see tests/loopback.py)."""

from loopback import run_inner_pytest


def test_lsl_backends_inside_loopback_only(tmp_path):
    r = run_inner_pytest(tmp_path, "tests/lsl_inner")
    assert " passed" in r.stdout and "skipped" not in r.stdout and "deselected" not in r.stdout, r.stdout
