"""The link model's test scales: the NLOS skew test and the two-sided robust scale."""

import numpy as np
import pytest

from app.core.topology import links


def _residuals(n: int, nlos_fraction: float, seed: int, b_m: float = 0.05):
    rng = np.random.default_rng(seed)
    e = rng.normal(0.0, b_m, n)
    bad = rng.random(n) < nlos_fraction
    e[bad] += rng.uniform(0.3, 3.0, int(bad.sum()))
    return e, np.zeros(n), np.ones(n)


@pytest.mark.parametrize("seed", range(5))
def test_a_few_gross_outliers_are_not_skew_but_a_quarter_of_nlos_is(seed):
    assert not links.nlos_skewed(*_residuals(120, 0.0, seed))
    assert not links.nlos_skewed(*_residuals(120, 0.05, seed))
    assert links.nlos_skewed(*_residuals(120, 0.25, seed))


def test_two_sided_scale_finds_the_link_sigma_despite_outliers_and_row_noise():
    e, _, one_h = _residuals(4000, 0.05, 7, b_m=0.05)
    base = np.full(e.size, 0.02 ** 2)
    e = e + np.random.default_rng(8).normal(0.0, 0.02, e.size)
    # 5 % gross outliers move the median of |e| by a few per cent only
    assert links.two_sided_b(e, base, one_h) == pytest.approx(0.05, rel=0.08)
    assert links.classical_b(e, base, one_h) > 0.15  # the classical scale is inflated
