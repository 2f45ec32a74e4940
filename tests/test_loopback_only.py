"""The network tests (LSL backends against real pylsl outlets; CANopen drives in another process
over udp_multicast) run inside loopback-only: see tests/loopback.py and tests/net_inner/."""

import json

from loopback import run_inner_pytest


def test_network_backends_inside_loopback_only(tmp_path):
    figures = tmp_path / "figures.json"
    r = run_inner_pytest(tmp_path, "tests/net_inner", extra_env={"EWREHAB_NET_FIGURES": str(figures)})
    assert " passed" in r.stdout and "skipped" not in r.stdout and "deselected" not in r.stdout, r.stdout
    assert figures.exists()
    print(json.dumps(json.loads(figures.read_text()), indent=1))
