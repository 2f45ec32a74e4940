"""Shape and dtype checks for the public entry points, so that no numba kernel (which does not
bounds-check) ever sees an array of the wrong size, and a wrong input is a one-line
:class:`~ewrehab.errors.UserInputError` instead of a crash or uninitialised memory."""

from __future__ import annotations

from typing import Any

import numpy as np

from .errors import UserInputError


def as_float(x: Any, name: str) -> np.ndarray:
    """``x`` as a float64 array; anything not real-numeric (strings, objects, complex) is refused."""
    arr = np.asarray(x)
    if arr.dtype.kind not in "biuf":
        raise UserInputError(f"{name} must be real numbers, got dtype {arr.dtype}")
    return arr.astype(np.float64, copy=False)


_F64 = np.dtype(np.float64)  # the native float64 descriptor numpy shares between arrays


def vector(x: Any, n: int, name: str) -> np.ndarray:
    """One sample of ``n`` values: shape (n,) (or (1, n); a scalar when n = 1), float64, contiguous."""
    if type(x) is np.ndarray and x.dtype is _F64 and x.shape == (n,) and x.flags.c_contiguous:
        return x  # the per-tick fast path
    arr = as_float(x, name)
    if arr.shape not in ((n,), (1, n)) and not (n == 1 and arr.ndim == 0):
        raise UserInputError(f"{name} must have shape ({n},), got {arr.shape}")
    return np.ascontiguousarray(arr.reshape(n))


def block(x: Any, k: int, name: str, n: int | None = None) -> np.ndarray:
    """Rows of ``k`` values: shape (rows, k) (or (rows,) when k = 1), float64, C-contiguous;
    ``n`` rows if given. A flat array for k > 1 is refused: it would be read as interleaved samples."""
    arr = as_float(x, name)
    if arr.ndim == 1 and k == 1:
        arr = arr.reshape(-1, 1)
    if arr.ndim != 2 or arr.shape[1] != k or (n is not None and arr.shape[0] != n):
        want = f"({'n' if n is None else n}, {k})" + (" or (n,)" if k == 1 else "")
        raise UserInputError(f"{name} must have shape {want}, got {arr.shape}")
    return np.ascontiguousarray(arr)
