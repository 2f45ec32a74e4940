"""sEMG RMS -> muscle force: the quadratic model of Eq 16, F = a0 + a1*RMS + a2*RMS^2.

RMS is in volts, force in newtons. The model is an estimator in the scikit-learn sense:
the constructor stores options, :meth:`QuadraticForceModel.fit` returns ``self`` and sets the
learned attributes ``coef_`` (a0, a1, a2), ``r2_``, ``residual_sd_n`` and ``n_samples_``.
:func:`quadratic_tick` is the per-sample kernel that the composed sensing chain calls.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from numba import njit

from ..errors import UserInputError

MIN_FIT_SAMPLES = 20
_MODEL_KEYS = {"model", "equation", "muscle", "direction", "nonnegative", "coef", "r2", "residual_sd_n", "n_samples"}


@njit(cache=True, nogil=True)
def quadratic_tick(coef: np.ndarray, rms_v: float, floor_n: float) -> float:
    """Force (N) for one RMS value (V); output is clipped below at ``floor_n`` (-inf for none)."""
    f = coef[0] + rms_v * (coef[1] + rms_v * coef[2])
    return f if f > floor_n else floor_n


class QuadraticForceModel:
    """Least-squares quadratic map from sEMG RMS (V) to force (N) (Eq 16).

    ``nonnegative`` clips predictions at 0 N, since a muscle only pulls; ``muscle`` and
    ``direction`` (+1 or -1) record which joint direction the muscle drives.
    """

    def __init__(self, muscle: str = "biceps", direction: int = 1, nonnegative: bool = True) -> None:
        self.muscle = muscle
        self.direction = direction
        self.nonnegative = nonnegative

    @property
    def floor_n(self) -> float:
        """Lower clip of predictions, N."""
        return 0.0 if self.nonnegative else -np.inf

    def fit(self, rms_v: np.ndarray, force_n: np.ndarray) -> "QuadraticForceModel":
        """Fit a0, a1, a2 by least squares; rejects too little or degenerate data."""
        r = np.asarray(rms_v, dtype=np.float64).ravel()
        f = np.asarray(force_n, dtype=np.float64).ravel()
        if r.shape != f.shape:
            raise UserInputError(f"RMS and force differ in length ({r.size} vs {f.size})")
        ok = np.isfinite(r) & np.isfinite(f)
        r, f = r[ok], f[ok]
        if r.size < MIN_FIT_SAMPLES:
            raise UserInputError(f"too little data to fit the force model: {r.size} samples, need {MIN_FIT_SAMPLES}")
        scale = float(np.max(np.abs(r)))
        if scale <= 0 or np.ptp(r) <= 1e-9 * scale:
            raise UserInputError("degenerate data for the force model: the sEMG RMS does not vary")
        if np.ptp(f) <= 0:
            raise UserInputError("degenerate data for the force model: the force does not vary")
        z = r / scale
        design = np.column_stack([np.ones_like(z), z, z * z])
        sol, _, rank, _ = np.linalg.lstsq(design, f, rcond=None)
        if rank < 3:
            raise UserInputError("degenerate data for the force model: fewer than 3 distinct RMS levels")
        self.coef_ = np.array([sol[0], sol[1] / scale, sol[2] / scale**2])
        resid = f - design @ sol
        self.r2_ = float(1.0 - np.sum(resid**2) / np.sum((f - f.mean()) ** 2))
        self.residual_sd_n = float(np.std(resid, ddof=3))
        self.n_samples_ = int(r.size)
        return self

    def _check_fitted(self) -> None:
        if not hasattr(self, "coef_"):
            raise UserInputError("the force model is not fitted: call fit() or load a model file")

    def predict(self, rms_v: np.ndarray) -> np.ndarray:
        """Force (N) for RMS values (V), any shape."""
        self._check_fitted()
        r = np.asarray(rms_v, dtype=np.float64)
        f = self.coef_[0] + r * (self.coef_[1] + r * self.coef_[2])
        return np.maximum(f, self.floor_n)

    def to_dict(self) -> dict:
        """JSON-ready description with coefficients and fit quality."""
        self._check_fitted()
        return {
            "model": "quadratic",
            "equation": "F_N = a0 + a1*RMS_V + a2*RMS_V**2 (Eq 16)",
            "muscle": self.muscle,
            "direction": self.direction,
            "nonnegative": self.nonnegative,
            "coef": [float(c) for c in self.coef_],
            "r2": self.r2_,
            "residual_sd_n": self.residual_sd_n,
            "n_samples": self.n_samples_,
        }

    @classmethod
    def from_dict(cls, d: dict) -> "QuadraticForceModel":
        """Inverse of :meth:`to_dict`; rejects malformed input."""
        try:
            coef = np.array([float(c) for c in d["coef"]])
            if coef.shape != (3,) or not np.all(np.isfinite(coef)):
                raise ValueError
            m = cls(str(d.get("muscle", "biceps")), int(d.get("direction", 1)), bool(d.get("nonnegative", True)))
            m.coef_ = coef
            m.r2_ = float(d.get("r2", np.nan))
            m.residual_sd_n = float(d.get("residual_sd_n", np.nan))
            m.n_samples_ = int(d.get("n_samples", 0))
            m.extra_ = {k: v for k, v in d.items() if k not in _MODEL_KEYS}
        except (KeyError, TypeError, ValueError):
            raise UserInputError("malformed force model: expected 'coef' with three finite numbers") from None
        return m

    def save(self, path: str | Path, extra: dict | None = None) -> dict:
        """Write the model as JSON, with ``extra`` entries (e.g. how the RMS was computed) beside
        it; returns what was written. :meth:`load` gives the extras back as ``extra_``."""
        from ..io.atomic import write_json  # strict JSON, written to a temporary name and renamed

        d = self.to_dict() | (extra or {})
        write_json(path, d)
        return d

    @classmethod
    def load(cls, path: str | Path) -> "QuadraticForceModel":
        """Read a model written by :meth:`save`."""
        p = Path(path)
        if not p.is_file():
            raise UserInputError(f"model file not found: {p}")
        try:
            d = json.loads(p.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise UserInputError(f"model file is not JSON: {p}") from None
        if not isinstance(d, dict):
            raise UserInputError(f"model file is not a JSON object: {p}")
        return cls.from_dict(d)
