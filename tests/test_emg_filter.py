import numpy as np
import pytest
from scipy import signal

from ewrehab.errors import UserInputError
from ewrehab.sensing.emg_filter import EmgFilter, design_emg_sos, filter_emg


def test_matches_scipy_sosfilt_and_has_expected_band():
    rng = np.random.default_rng(1)
    x = rng.standard_normal((4000, 3))
    sos = design_emg_sos(1000.0, notch_hz=50.0)
    assert sos.shape == (5, 6)  # 4 band-pass sections + 1 notch
    np.testing.assert_allclose(filter_emg(x, 1000.0, notch_hz=50.0), signal.sosfilt(sos, x, axis=0), atol=1e-12)
    w, h = signal.sosfreqz(sos, worN=[5.0, 100.0, 50.0, 490.0], fs=1000.0)
    gain = np.abs(h)
    assert gain[0] < 0.01 and abs(gain[1] - 1) < 0.05 and gain[2] < 0.01 and gain[3] < 0.2


def test_upper_edge_clipped_below_nyquist_at_low_rates():
    sos = design_emg_sos(500.0)  # 450 Hz would be above Nyquist (250 Hz)
    _, h = signal.sosfreqz(sos, worN=[100.0], fs=500.0)
    assert abs(abs(h[0]) - 1) < 0.05
    with pytest.raises(UserInputError):
        design_emg_sos(30.0)


@pytest.mark.parametrize("fs", [500.0, 1000.0, 1926.0, 2000.0])
def test_streaming_equals_batch_for_random_blocks(fs):
    rng = np.random.default_rng(2)
    x = rng.standard_normal((3000, 3))
    ref = filter_emg(x, fs, notch_hz=60.0)
    f = EmgFilter(fs, notch_hz=60.0)
    out, i = [], 0
    while i < len(x):
        n = int(rng.integers(1, 200))
        out.append(f.process_block(x[i : i + n]))
        i += n
    np.testing.assert_array_equal(np.vstack(out), ref)
    f.reset()
    steps = np.array([f.step(row) for row in x[:500]])
    np.testing.assert_array_equal(steps, ref[:500])
