"""Measured figures the inner network tests hand back to the outer run (a JSON file)."""

import json
import os
from pathlib import Path


def record(key: str, value) -> None:
    path = os.environ.get("EWREHAB_NET_FIGURES")
    if not path:
        return
    p = Path(path)
    data = json.loads(p.read_text()) if p.exists() else {}
    data[key] = value
    p.write_text(json.dumps(data))
