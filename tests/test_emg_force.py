import numpy as np
import pytest

from ewrehab.errors import UserInputError
from ewrehab.sensing.emg_force import QuadraticForceModel, quadratic_tick


def test_recovers_known_coefficients_and_reports_fit_quality(tmp_path):
    rng = np.random.default_rng(0)
    rms = rng.uniform(0, 5e-4, 2000)  # V
    true = np.array([0.5, 4e3, 2e7])
    force = true[0] + true[1] * rms + true[2] * rms**2 + rng.normal(0, 0.1, rms.size)
    m = QuadraticForceModel().fit(rms, force)
    np.testing.assert_allclose(m.coef_, true, rtol=0.05, atol=0.02)
    assert m.r2_ > 0.99 and abs(m.residual_sd_n - 0.1) < 0.01 and m.n_samples_ == 2000
    p = tmp_path / "model.json"
    m.save(p)
    m2 = QuadraticForceModel.load(p)
    np.testing.assert_array_equal(m2.coef_, m.coef_)
    np.testing.assert_allclose(m2.predict(rms[:10]), m.predict(rms[:10]))
    assert quadratic_tick(m.coef_, m.limits(), float(rms[3]))[0] == pytest.approx(float(m.predict(rms[3])))


def test_predictions_clip_at_zero_for_a_pulling_muscle():
    m = QuadraticForceModel()
    m.coef_ = np.array([-1.0, 0.0, 0.0])
    assert m.predict(np.array([0.1])) == 0.0
    m.nonnegative = False
    assert m.predict(np.array([0.1])) == -1.0


@pytest.mark.parametrize("rms,force", [
    (np.ones(5), np.arange(5.0)),                   # too few
    (np.ones(100), np.arange(100.0)),               # RMS constant
    (np.linspace(0, 1, 100), np.ones(100)),         # force constant
    (np.repeat([0.1, 0.2], 50), np.arange(100.0)),  # only two RMS levels
])
def test_rejects_degenerate_fits(rms, force):
    with pytest.raises(UserInputError):
        QuadraticForceModel().fit(rms, force)


def test_unfitted_and_malformed(tmp_path):
    with pytest.raises(UserInputError):
        QuadraticForceModel().predict(np.ones(3))
    p = tmp_path / "bad.json"
    p.write_text('{"coef": [1, 2]}')
    with pytest.raises(UserInputError):
        QuadraticForceModel.load(p)
    with pytest.raises(UserInputError):
        QuadraticForceModel.load(tmp_path / "missing.json")


def test_extra_entries_round_trip_beside_the_model(tmp_path):
    m = QuadraticForceModel()
    m.coef_, m.r2_, m.residual_sd_n, m.n_samples_ = np.array([0.1, 2e3, 1e6]), 0.9, 0.2, 100
    p = tmp_path / "m.json"
    written = m.save(p, extra={"rms_window_ms": 50.0, "notch_hz": None})
    assert written["rms_window_ms"] == 50.0 and written["coef"] == [0.1, 2e3, 1e6]
    back = QuadraticForceModel.load(p)
    assert back.extra_ == {"rms_window_ms": 50.0, "notch_hz": None}
    np.testing.assert_array_equal(back.coef_, m.coef_)
