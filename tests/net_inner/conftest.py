"""These tests open network sockets (LSL outlets and inlets, CAN over UDP multicast): they run
only inside loopback-only with the localhost-only LSL configuration (``tests/test_loopback_only.py``
starts them there)."""

import os
import socket

import pytest

INNER = os.environ.get("EWREHAB_LOOPBACK_INNER") == "1" and "LSLAPICFG" in os.environ
if not INNER:
    collect_ignore_glob = ["test_*.py"]
else:
    ifaces = sorted(name for _, name in socket.if_nameindex())  # this namespace's interfaces
    if ifaces != ["lo"]:
        pytest.exit(f"refusing to run network tests in a namespace with interfaces {ifaces}", returncode=4)
