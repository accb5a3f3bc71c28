"""Tag localization (eq. 17, fast path) and downlink TDoA against ground truth."""

import numpy as np
import pytest

from app.core.uncertainty import heatmap
from app.core.uncertainty import localize
from app.core.uncertainty import tdoa
from app.errors import InputError

ANCHORS = np.array([[0.3, 0.4, 2.6], [19.6, 0.5, 2.9], [19.5, 14.6, 2.5], [0.4, 14.5, 3.2],
                    [10.1, 0.3, 2.8], [19.7, 7.4, 3.0], [9.8, 14.7, 2.7], [0.2, 7.6, 2.9]])
C_LIGHT = 299_702_547.0


def _anchor_cov(rng, n=8):
    m = rng.normal(size=(3 * n, 3 * n)) * 0.01
    c = m @ m.T / 3
    c[2::3, 2::3] *= 20                    # heights much less certain, as on real sites
    return c


def test_eq17_estimates_are_consistent_with_their_covariance():
    rng = np.random.default_rng(1)
    cov = _anchor_cov(rng)
    low = np.linalg.cholesky(cov)
    inside, n = 0, 300
    for _ in range(n):
        t = np.array([rng.uniform(2, 18), rng.uniform(2, 13), rng.uniform(0.8, 1.5)])
        a_hat = ANCHORS + (low @ rng.normal(size=24)).reshape(8, 3)
        r = np.linalg.norm(ANCHORS - t, axis=1) + rng.normal(0, 0.05, 8)
        fix = localize.localize_tag(np.arange(8), r, a_hat, cov, 0.05)
        assert fix.success
        e = fix.position_m - t
        inside += e @ np.linalg.solve(fix.covariance_m2, e) <= 9
    assert inside / n > 0.94


def test_fast_path_agrees_with_eq17_and_gives_the_eq18_covariance():
    rng = np.random.default_rng(2)
    cov = _anchor_cov(rng)
    t = np.array([7.0, 5.0, 1.2])
    r = np.linalg.norm(ANCHORS - t, axis=1) + rng.normal(0, 0.05, 8)
    full = localize.localize_tag(np.arange(8), r, ANCHORS, cov, 0.05, method="full")
    fast = localize.localize_tag(np.arange(8), r, ANCHORS, cov, 0.05, method="fast")
    assert np.linalg.norm(full.position_m - fast.position_m) < 0.01
    s3, _ = heatmap.localization_sigma3(ANCHORS, cov, 0.05, fast.position_m[None])
    lam = np.linalg.eigvalsh(fast.covariance_m2[:2, :2]).max()
    assert 3 * np.sqrt(lam) == pytest.approx(s3[0], rel=1e-9)
    # eq. 17 moves the anchors it sees towards the ranges, and only within their prior
    assert not np.allclose(full.anchors_m, ANCHORS)
    assert np.abs(full.anchors_m - ANCHORS).max() < 5 * np.sqrt(cov.diagonal().max())


def test_subset_of_anchors_and_unseen_anchor_update():
    cov = np.eye(24) * 1e-4
    t = np.array([5.0, 4.0, 1.0])
    seen = np.array([0, 4, 7, 3, 6])
    r = np.linalg.norm(ANCHORS[seen] - t, axis=1)
    fix = localize.localize_tag(seen, r, ANCHORS, cov, 0.02)
    assert np.allclose(fix.position_m, t, atol=1e-6)
    # no cross-covariance: anchors the tag does not see stay where they were
    assert np.allclose(fix.anchors_m[[1, 2, 5]], ANCHORS[[1, 2, 5]])


def test_localization_input_checks():
    with pytest.raises(InputError, match="at least 3"):
        localize.localize_tag([0, 1], [3.0, 4.0], ANCHORS, None, 0.05)
    with pytest.raises(InputError, match="positive"):
        localize.localize_tag([0, 1, 2], [3.0, -4.0, 5.0], ANCHORS, None, 0.05)
    with pytest.raises(InputError, match="once"):
        localize.localize_tag([0, 0, 2], [3.0, 4.0, 5.0], ANCHORS, None, 0.05)


def test_tdoa_recovers_position_and_clock_offset_exactly_without_noise():
    x = np.array([12.0, 9.0, 1.1])
    arrival = np.linalg.norm(ANCHORS - x, axis=1) / C_LIGHT + 0.0371
    fix = tdoa.tdoa_localize(ANCHORS, arrival, 0.1e-9)
    assert fix.success
    assert np.allclose(fix.position_m, x, atol=1e-6)
    assert fix.offset_s == pytest.approx(0.0371, abs=1e-14)


def test_tdoa_monte_carlo_against_synthetic_corrected_time_differences():
    rng = np.random.default_rng(3)
    sigma_t = 0.15e-9
    inside, n = 0, 200
    for _ in range(n):
        x = np.array([rng.uniform(2, 18), rng.uniform(2, 13), rng.uniform(0.8, 1.5)])
        arrival = (np.linalg.norm(ANCHORS - x, axis=1) / C_LIGHT + rng.uniform(0, 1)
                   + rng.normal(0, sigma_t, 8))
        fix = tdoa.tdoa_localize(ANCHORS, arrival, sigma_t)
        e = fix.position_m - x
        # never the mirror above the ceiling (the vertical is weak in TDoA)
        assert fix.position_m[2] <= ANCHORS[:, 2].mean() + 1e-9
        inside += e @ np.linalg.solve(fix.covariance_m2, e) <= 9
    assert inside / n > 0.94


def test_tdoa_needs_four_talkers():
    with pytest.raises(InputError, match="at least 4"):
        tdoa.tdoa_localize(ANCHORS[:3], [0.0, 1e-9, 2e-9], 1e-10)
