"""Kalman fusion of the measured force with the sEMG-estimated force (Eqs 17-18).

Model, per fused channel (scalar, newtons):

- state ``x_k``: the interaction force the subject intends at the handle, N;
- ``A = 1``, ``B = 1``; the control input ``u_{k-1} = F_emg,k - F_emg,k-1`` is the increment of
  the sEMG-estimated force over the sample, so the prediction moves as soon as the muscle does;
- ``H = 1``; the measurement ``y_k`` is the force measured by the handle sensor, N;
- ``Q``: process-noise variance, N^2 (how far the sEMG increment can be wrong per sample);
- ``R``: measurement-noise variance, N^2.

The innovation is the standard ``y_k - H x^-_k`` (the printed Eq 18 has ``H x_{k-1}``).

Design by target gain: the paper quotes the converged gain ``K`` (0.3 ... 0.6). A gain applied
every 1 ms sample forgets the sEMG increment within 1/K samples (a few ms) and gives no lead, so
``K`` is stated per *fusion period* ``T_f`` (our choice, not the paper's: the paper's K_k is
the per-step gain of Eq 18, and its 50 ms W_Trans belongs to Eq 15's framing of the
active-segment envelope, not to the RMS or the fusion): the per-sample filter is designed so
that the measurement pulls the estimate by the fraction K per ``T_f``, i.e.
``(1 - k_s)**N = 1 - K`` with ``N = T_f*fs``; the per-sample K_k that actually runs is k_s
(0.0071, 0.0102, 0.0138, 0.0182 for K = 0.3 ... 0.6 per 50 ms at 1 kHz). ``Q`` and ``R`` follow from the
discrete algebraic Riccati equation in closed form and are checked with
:func:`scipy.linalg.solve_discrete_are`. ``K = 1`` gives ``R = 0`` and reproduces the measured
force exactly.
"""

from __future__ import annotations

import numpy as np
from numba import njit
from scipy import linalg

from ..arrays import as_float, block, vector
from ..errors import UserInputError


def per_sample_gain(gain: float, period_samples: float) -> float:
    """Per-sample gain k_s with (1 - k_s)**N = 1 - gain, N = fusion period in samples."""
    if not 0.0 < gain <= 1.0:
        raise UserInputError(f"Kalman gain must be in (0, 1], got {gain}")
    if period_samples < 1.0:
        raise UserInputError(f"fusion period must be at least one sample, got {period_samples:g}")
    return 1.0 - (1.0 - gain) ** (1.0 / period_samples)


def noise_for_gain(gain: float, r: float = 1.0) -> tuple[float, float]:
    """(Q, R) for which the scalar filter A = H = 1 converges to ``gain`` (N^2 each).

    From the Riccati fixed point P- = P + Q, K = P-/(P- + R), P = (1 - K) P-:
    Q = K^2 R / (1 - K). For K = 1: R = 0 and Q = r.
    """
    if not 0.0 < gain <= 1.0:
        raise UserInputError(f"Kalman gain must be in (0, 1], got {gain}")
    if gain == 1.0:
        return float(r), 0.0
    return gain * gain * r / (1.0 - gain), float(r)


def steady_state_gain(a: float, h: float, q: float, r: float) -> float:
    """Converged Kalman gain of a scalar system, from scipy's DARE solver (R > 0)."""
    p_prior = linalg.solve_discrete_are(np.array([[a]]), np.array([[h]]), np.array([[q]]), np.array([[r]]))[0, 0]
    return float(p_prior * h / (h * p_prior * h + r))


@njit(cache=True, nogil=True)
def kalman_tick(state: np.ndarray, q: float, r: float, u: float, y: float) -> float:
    """One Eq 18 step. ``state`` = [x, P, K] is updated in place; returns the fused force (N)."""
    x_prior = state[0] + u
    p_prior = state[1] + q
    denom = p_prior + r
    k = p_prior / denom if denom > 0.0 else 1.0
    state[0] = (1.0 - k) * x_prior + k * y  # = x_prior + k*(y - x_prior), exact at k = 1
    state[1] = (1.0 - k) * p_prior
    state[2] = k
    return state[0]


@njit(cache=True, nogil=True)
def kalman_block(state: np.ndarray, q: float, r: float, f_emg_prev: np.ndarray,
                 f_emg: np.ndarray, y: np.ndarray, out: np.ndarray) -> None:
    """Fuse blocks of shape (n, channels); ``state`` is (channels, 3), ``f_emg_prev`` (channels,)."""
    for i in range(y.shape[0]):
        for c in range(y.shape[1]):
            u = f_emg[i, c] - f_emg_prev[c]
            f_emg_prev[c] = f_emg[i, c]
            out[i, c] = kalman_tick(state[c], q, r, u, y[i, c])


class KalmanFusion:
    """Streaming Kalman fusion of measured force (N) and sEMG-estimated force (N).

    ``gain`` is the target converged gain per ``period_ms`` (see module docstring);
    ``period_ms`` equal to one sample gives the plain per-sample filter. ``r_n2`` sets the
    measurement variance scale (only Q/R matters for the estimate). The filter starts at the
    Riccati steady state unless ``p0`` is given, so the gain is at its target from the first sample.
    """

    def __init__(self, fs_hz: float, gain: float = 0.4, period_ms: float = 50.0,
                 n_channels: int = 1, r_n2: float = 1.0, p0: float | None = None) -> None:
        if type(n_channels) is not int or n_channels < 1:
            raise UserInputError(f"n_channels must be a positive integer, got {n_channels!r}")
        if not fs_hz > 0:
            raise UserInputError(f"sampling rate must be positive, got {fs_hz} Hz")
        self.fs_hz = fs_hz
        self.gain = gain
        self.period_ms = period_ms
        self.n_channels = n_channels
        self.r_n2 = r_n2
        self.p0 = p0
        self.sample_gain = per_sample_gain(gain, period_ms * 1e-3 * fs_hz)
        self.q, self.r = noise_for_gain(self.sample_gain, r_n2)
        self.reset()

    @property
    def steady_prior_variance(self) -> float:
        """Converged prior variance P-, N^2."""
        return self.q / self.sample_gain

    def reset(self, x0: float | np.ndarray = 0.0, f_emg0: float | np.ndarray = 0.0) -> None:
        """Restart at force ``x0`` (N) with the last sEMG estimate ``f_emg0`` (N), per channel."""
        p = self.steady_prior_variance - self.q if self.p0 is None else self.p0
        self.state = np.zeros((self.n_channels, 3))
        self.state[:, 0] = x0
        self.state[:, 1] = p
        self.f_emg_prev = np.zeros(self.n_channels)
        self.f_emg_prev[:] = f_emg0

    @property
    def gain_now(self) -> np.ndarray:
        """Current per-sample Kalman gain K_k per channel."""
        return self.state[:, 2].copy()

    def step(self, f_emg: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Fuse one sample per channel: sEMG estimate and measurement, N."""
        c = self.n_channels
        out = np.empty((1, c))
        kalman_block(self.state, self.q, self.r, self.f_emg_prev, vector(f_emg, c, "f_emg").reshape(1, c),
                     vector(y, c, "y").reshape(1, c), out)
        return out[0]

    def process_block(self, f_emg: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Fuse blocks of shape (n, channels), N; state carries over."""
        yy = block(y, self.n_channels, "y")
        fe = block(f_emg, self.n_channels, "f_emg", yy.shape[0])
        out = np.empty_like(yy)
        kalman_block(self.state, self.q, self.r, self.f_emg_prev, fe, yy, out)
        return out


def fuse_forces(f_emg: np.ndarray, y: np.ndarray, fs_hz: float, gain: float = 0.4,
                period_ms: float = 50.0) -> np.ndarray:
    """Batch form: fuse whole (n,) or (n, channels) series from a rest start at the first value."""
    yy = as_float(y, "y")
    if yy.ndim not in (1, 2) or len(yy) == 0:
        raise UserInputError(f"y must have shape (n,) or (n, channels) with n >= 1, got {yy.shape}")
    y2 = block(yy, 1 if yy.ndim == 1 else yy.shape[1], "y")
    fe = block(f_emg, y2.shape[1], "f_emg", y2.shape[0])
    kf = KalmanFusion(fs_hz, gain, period_ms, n_channels=y2.shape[1])
    kf.reset(x0=y2[0], f_emg0=fe[0])
    return kf.process_block(fe, y2).reshape(yy.shape)
