"""C3D files (motion-capture labs) through ezc3d: the analog channels, which carry sEMG and load cells."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import UserInputError


@dataclass
class C3dAnalogs:
    """A C3D file's analog channels: ``names`` with their unit as ``'label (unit)'``, ``data``
    (k, n) in those units (ezc3d has applied the file's scales and offsets), ``rate_hz``."""

    names: list[str]
    data: np.ndarray
    rate_hz: float | None


def read_c3d_analogs(path: str | Path) -> C3dAnalogs:
    """Read the analog channels of ``path``; a bad file raises a one-line UserInputError."""
    import ezc3d

    path = Path(path)
    try:
        c = ezc3d.c3d(str(path))
    except Exception as e:  # ezc3d raises RuntimeError and others for a bad file
        raise UserInputError(f"cannot read C3D file {path.name}: {' '.join(str(e).split())}") from None
    par = c["parameters"]["ANALOG"]
    labels = [str(s).strip() for s in par["LABELS"]["value"]]
    units = [str(s).strip() for s in par["UNITS"]["value"]] if "UNITS" in par else []
    x = np.asarray(c["data"]["analogs"], dtype=np.float64)[0]
    if not labels or x.size == 0:
        raise UserInputError(f"{path.name} has no analog channels")
    names = [lab + (f" ({units[j]})" if j < len(units) and units[j] else "") for j, lab in enumerate(labels)]
    rate = float(np.asarray(par["RATE"]["value"]).ravel()[0])
    return C3dAnalogs(names, x, rate if rate > 0 else None)
