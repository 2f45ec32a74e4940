"""The console bound to a non-loopback address (0.0.0.0): only inside loopback-only, where the
namespace has nothing but the loopback interface (``tests/test_console_access.py`` starts it there)."""

import os
import socket
import sys
from pathlib import Path

import pytest

INNER = os.environ.get("EWREHAB_LOOPBACK_INNER") == "1"
if not INNER:
    collect_ignore_glob = ["test_*.py"]
else:
    ifaces = sorted(name for _, name in socket.if_nameindex())  # this namespace's interfaces
    if ifaces != ["lo"]:
        pytest.exit(f"refusing to bind 0.0.0.0 in a namespace with interfaces {ifaces}", returncode=4)
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # console_helpers
