"""Causal sEMG pre-filtering: Butterworth band-pass and optional mains notch (paper section 2.2).

Filters are designed with :mod:`scipy.signal` as second-order sections and run by a numba
per-sample kernel, so that the streaming form (:meth:`EmgFilter.step`,
:meth:`EmgFilter.process_block`) and the batch form (:func:`filter_emg`) are the same code.
Input and output are in volts.
"""

from __future__ import annotations

import numpy as np
from numba import njit
from scipy import signal

from ..arrays import as_float, block, vector
from ..errors import UserInputError


def design_emg_sos(
    fs_hz: float,
    low_hz: float = 20.0,
    high_hz: float = 450.0,
    order: int = 4,
    notch_hz: float | None = None,
    notch_q: float = 30.0,
) -> np.ndarray:
    """Second-order sections of the band-pass (and notch) for sampling rate ``fs_hz``.

    The upper edge is clipped to 0.45*fs so that the design stays below Nyquist at any rate.
    ``order`` is the Butterworth prototype order (4 -> an 8th-order band-pass, 4 sections).
    """
    if fs_hz <= 0:
        raise UserInputError(f"sampling rate must be positive, got {fs_hz} Hz")
    nyq = fs_hz / 2.0
    high = min(high_hz, 0.45 * fs_hz)
    if not 0 < low_hz < high:
        raise UserInputError(
            f"band-pass {low_hz}-{high_hz} Hz is empty at fs={fs_hz} Hz (upper edge clipped to {high:g} Hz)"
        )
    sos = signal.butter(order, [low_hz, high], btype="bandpass", fs=fs_hz, output="sos")
    if notch_hz is not None:
        if not 0 < notch_hz < nyq:
            raise UserInputError(f"notch at {notch_hz} Hz is outside (0, {nyq:g}) Hz")
        b, a = signal.iirnotch(notch_hz, notch_q, fs=fs_hz)
        sos = np.vstack([sos, signal.tf2sos(b, a)])
    return np.ascontiguousarray(sos, dtype=np.float64)


@njit(cache=True, nogil=True)
def sos_tick(sos: np.ndarray, zi: np.ndarray, x: float) -> float:
    """One sample through cascaded biquads (transposed direct form II); updates ``zi`` in place."""
    y = x
    for s in range(sos.shape[0]):
        b0, b1, b2 = sos[s, 0], sos[s, 1], sos[s, 2]
        a1, a2 = sos[s, 4], sos[s, 5]
        out = b0 * y + zi[s, 0]
        zi[s, 0] = b1 * y - a1 * out + zi[s, 1]
        zi[s, 1] = b2 * y - a2 * out
        y = out
    return y


@njit(cache=True, nogil=True)
def sos_block(sos: np.ndarray, zi: np.ndarray, x: np.ndarray, out: np.ndarray) -> None:
    """Filter a block of shape (n, channels); ``zi`` has shape (channels, sections, 2)."""
    for c in range(x.shape[1]):  # channel outermost: one state row stays in registers
        z = zi[c]
        for i in range(x.shape[0]):
            out[i, c] = sos_tick(sos, z, x[i, c])


class EmgFilter:
    """Streaming multi-channel band-pass + notch filter (volts in, volts out).

    Parameters are stored by the constructor; state starts at rest (zeros) and is kept
    between calls. ``step`` takes one sample per channel, ``process_block`` a (n, channels)
    block; both run :func:`sos_tick`.
    """

    def __init__(
        self,
        fs_hz: float,
        n_channels: int = 3,
        low_hz: float = 20.0,
        high_hz: float = 450.0,
        order: int = 4,
        notch_hz: float | None = None,
    ) -> None:
        self.fs_hz = fs_hz
        self.n_channels = n_channels
        self.low_hz = low_hz
        self.high_hz = high_hz
        self.order = order
        self.notch_hz = notch_hz
        self.sos = design_emg_sos(fs_hz, low_hz, high_hz, order, notch_hz)
        self.reset()

    def reset(self) -> None:
        """Return to the rest state (all delay lines zero)."""
        self.zi = np.zeros((self.n_channels, self.sos.shape[0], 2))

    def step(self, x: np.ndarray) -> np.ndarray:
        """Filter one sample per channel, shape (channels,), volts."""
        x1 = vector(x, self.n_channels, "sEMG sample")
        out = np.empty(self.n_channels)
        for c in range(self.n_channels):
            out[c] = sos_tick(self.sos, self.zi[c], x1[c])
        return out

    def process_block(self, x: np.ndarray) -> np.ndarray:
        """Filter a block of shape (n, channels), volts; state carries over to the next call."""
        x2 = block(x, self.n_channels, "sEMG block")
        out = np.empty_like(x2)
        sos_block(self.sos, self.zi, x2, out)
        return out


def filter_emg(x: np.ndarray, fs_hz: float, **kwargs) -> np.ndarray:
    """Batch form: filter a whole (n,) or (n, channels) recording from rest, volts."""
    arr = as_float(x, "sEMG")
    if arr.ndim not in (1, 2):
        raise UserInputError(f"sEMG must have shape (n,) or (n, channels), got {arr.shape}")
    two_d = arr.reshape(len(arr), -1)
    f = EmgFilter(fs_hz, n_channels=two_d.shape[1], **kwargs)
    out = f.process_block(two_d)
    return out.reshape(arr.shape)
