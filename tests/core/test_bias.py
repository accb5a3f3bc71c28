"""The RSSI-to-bias model (eq. 8): recovery of known coefficients, robustness, real LOS data."""

import numpy as np
import pytest

from app.core.ranging import bias
from app.core.ranging.defaults import BiasCoefficients, default_bias, published_bias_table
from app.errors import InputError
from tests.core.hanyang_data import load_static

TRUE = BiasCoefficients(-0.12, 0.09, 78.0, 0.05)


def _samples(n=600, seed=0, outliers=0.0):
    rng = np.random.default_rng(seed)
    r = rng.uniform(-95, -61, n)
    e = bias.bias_m(r, TRUE) + rng.normal(0, 0.02, n)
    k = int(outliers * n)
    e[:k] += rng.uniform(0.3, 1.0, k)  # NLOS-like excess path
    return r, e


def test_fit_recovers_known_coefficients_with_honest_uncertainties():
    r, e = _samples()
    fit = bias.fit_bias(r, e)
    assert fit.success and fit.n == 600
    c = fit.coefficients
    for name, std in zip(("a1", "a2", "a3", "a4"), fit.std):
        assert abs(getattr(c, name) - getattr(TRUE, name)) < 4 * std, name
    grid = np.linspace(-95, -61, 50)
    assert np.max(np.abs(bias.bias_m(grid, c) - bias.bias_m(grid, TRUE))) < 0.01
    assert fit.rms_m == pytest.approx(0.02, rel=0.15)
    assert fit.residuals_m.shape == (600,)


def test_robust_loss_ignores_ten_percent_of_nlos_outliers():
    r, e = _samples(outliers=0.1, seed=1)
    grid = np.linspace(-95, -61, 50)
    robust = bias.fit_bias(r, e, loss="soft_l1", f_scale_m=0.03).coefficients
    plain = bias.fit_bias(r, e, loss="linear").coefficients
    err_robust = np.max(np.abs(bias.bias_m(grid, robust) - bias.bias_m(grid, TRUE)))
    err_plain = np.max(np.abs(bias.bias_m(grid, plain) - bias.bias_m(grid, TRUE)))
    assert err_robust < 0.02 < err_plain


def test_fit_of_the_published_table_matches_the_shipped_defaults():
    rsl, b = published_bias_table(5, 64)
    fit = bias.fit_bias(rsl, b, loss="linear")
    grid = np.linspace(-95, -61, 35)
    assert np.max(np.abs(bias.bias_m(grid, fit.coefficients) - bias.bias_m(grid, default_bias(5, 64)))) < 0.01
    assert fit.rms_m < 0.008


def test_fixed_shape_fits_only_the_offset_and_corrections_use_it():
    r, e = _samples(seed=2)
    start = BiasCoefficients(TRUE.a1, TRUE.a2, TRUE.a3, 0.0)
    fit = bias.fit_bias(r, e, start=start, fix_shape=True)
    assert fit.coefficients.a4 == pytest.approx(TRUE.a4, abs=0.005)
    assert (fit.coefficients.a1, fit.coefficients.a2, fit.coefficients.a3) == (TRUE.a1, TRUE.a2, TRUE.a3)
    measured = 10.0 + bias.bias_m(np.array([-70.0]), TRUE)
    assert bias.correct_ranges(measured, [-70.0], TRUE)[0] == pytest.approx(10.0)
    only_shape = bias.correct_ranges(measured, [-70.0], TRUE, include_a4=False)[0]
    assert only_shape == pytest.approx(10.0 + TRUE.a4)


def test_bad_samples_are_refused_with_a_reason():
    with pytest.raises(InputError, match="at least 5"):
        bias.fit_bias([-80, -81], [0.1, 0.2])
    with pytest.raises(InputError, match="spans only 1.0 dB"):
        bias.fit_bias(np.linspace(-80, -81, 20), np.zeros(20))
    with pytest.raises(InputError, match="finite"):
        bias.fit_bias([-80, np.nan, -70, -65, -90], [0.0] * 5)
    with pytest.raises(InputError, match="loss"):
        bias.fit_bias(*_samples(20), loss="L7")


def _hanyang_los(realdata):
    files = load_static(realdata, "LOS")
    rssi = np.concatenate([f.rows["rssi_dbm"] for f in files])
    err = np.concatenate([f.rows["distance_m"] - f.true_m for f in files])
    dist = np.concatenate([np.full(len(f), f.horizontal_m) for f in files])
    return rssi, err, dist


def test_tanh_model_fitted_on_some_real_distances_reduces_the_error_at_the_others(realdata):
    rssi, err, dist = _hanyang_los(realdata)
    train = np.isin(dist % 8, (0, 2))  # 2, 8, 10, 16, 18, ... m; tested on 4, 6, 12, 14, ... m
    test = ~train
    assert train.sum() > 10000 and test.sum() > 10000
    fit = bias.fit_bias(rssi[train], err[train])
    after = err[test] - bias.bias_m(rssi[test], fit.coefficients)
    before_mean, before_3s = err[test].mean(), 3 * err[test].std()
    after_mean, after_3s = after.mean(), 3 * after.std()
    # measured (see docs): before 0.215 m / 0.290 m, after 0.003 m / 0.152 m
    assert before_mean > 0.15
    assert abs(after_mean) < 0.02
    assert after_3s < 0.6 * before_3s
    assert fit.coefficients.a1 < 0  # bias grows as the signal weakens, as APS011 says
