"""Eq. 18 over a grid against brute-force inversion of the full Hessian, and against Monte
Carlo of the eq. 17 estimator."""

import numpy as np
import pytest

from app.core.uncertainty import heatmap
from app.core.uncertainty import localize

from tests.fixtures import scenarios
from app.core.topology.pipeline import SolveOptions, solve_topology
from app.errors import InputError


@pytest.fixture(scope="module")
def hall():
    sc = scenarios.hall(8)
    res = solve_topology(sc.ranges, sc.survey, SolveOptions(sigma_uwb_m=0.05))
    a = np.array([res.position(d) for d in res.anchor_ids])
    return sc, res, a, res.anchor_cov_m2


def _brute(a, cov, sigma, t, radio=np.inf):
    """Invert the whole (3 + 3n) information matrix of tag and anchors, crop the tag."""
    d = np.linalg.norm(t - a, axis=1)
    vis = np.flatnonzero(d <= radio)
    if vis.size < 3:
        return np.nan
    n = a.shape[0]
    jac = np.zeros((vis.size, 3 + 3 * n))
    for row, i in enumerate(vis):
        u = (t - a[i]) / d[i]
        jac[row, :3] = u
        jac[row, 3 + 3 * i:6 + 3 * i] = -u
    info = jac.T @ jac / sigma**2
    info[3:, 3:] += np.linalg.inv(cov)
    c = np.linalg.inv(info)[:2, :2]
    return 3 * np.sqrt(np.linalg.eigvalsh(c).max())


@pytest.mark.parametrize("gather", [False, True])
@pytest.mark.parametrize("radio", [np.inf, 11.0])
def test_vectorised_eq18_matches_full_hessian_inversion(hall, gather, radio, monkeypatch):
    if gather:
        monkeypatch.setattr(heatmap, "_FULL_ANCHORS", 0)
    _, res, a, cov = hall
    rng = np.random.default_rng(1)
    pts = np.column_stack([rng.uniform(-3, 23, 60), rng.uniform(-3, 18, 60), rng.uniform(0, 2, 60)])
    s3, vis = heatmap.localization_sigma3(a, cov, res.sigma_uwb_m, pts, radio)
    ref = np.array([_brute(a, cov, res.sigma_uwb_m, p, radio) for p in pts])
    assert np.array_equal(np.isnan(s3), np.isnan(ref))
    ok = np.isfinite(ref)
    assert ok.sum() > 10
    assert np.allclose(s3[ok], ref[ok], rtol=1e-9)
    naive = np.array([heatmap.sigma3_naive(a, cov, res.sigma_uwb_m, p, radio) for p in pts[ok]])
    assert np.allclose(s3[ok], naive, rtol=1e-8)
    assert np.array_equal(vis, (np.linalg.norm(pts[:, None] - a[None], axis=2) <= radio).sum(1))


def test_cells_seeing_fewer_than_three_anchors_are_not_covered(hall):
    _, res, a, cov = hall
    g = heatmap.grid(a, cov, res.sigma_uwb_m, 1.0, (-10, 30, -10, 25), 0.5, radio_range_m=8.0)
    assert np.array_equal(np.isnan(g.sigma3_m), g.visible < 3)
    assert np.isnan(g.sigma3_m).any() and np.isfinite(g.sigma3_m).any()
    assert g.sigma3_m.shape == (g.y_m.size, g.x_m.size) == (71, 81)


def test_anchor_uncertainty_adds_to_the_map(hall):
    _, res, a, cov = hall
    pts = np.array([[10.0, 7.0, 1.0], [3.0, 3.0, 1.0]])
    with_anchor, _ = heatmap.localization_sigma3(a, cov, res.sigma_uwb_m, pts)
    exact, _ = heatmap.localization_sigma3(a, np.zeros_like(cov), res.sigma_uwb_m, pts)
    assert np.all(with_anchor > exact)


def test_predicted_uncertainty_matches_monte_carlo_of_eq17(hall):
    """Anchors drawn from N(a, Ca), ranges from N(|a - t|, s^2): the scatter of the eq. 17
    estimates has the covariance eq. 18 predicts."""
    _, res, a, cov = hall
    rng = np.random.default_rng(2)
    low = np.linalg.cholesky(cov + 1e-12 * np.eye(cov.shape[0]))
    t = np.array([12.0, 5.0, 1.1])
    s3, _ = heatmap.localization_sigma3(a, cov, res.sigma_uwb_m, t[None])
    errs = []
    for _ in range(400):
        a_hat = a + (low @ rng.normal(size=cov.shape[0])).reshape(-1, 3)
        r = np.linalg.norm(a - t, axis=1) + rng.normal(0, res.sigma_uwb_m, a.shape[0])
        fix = localize.localize_tag(np.arange(a.shape[0]), r, a_hat, cov, res.sigma_uwb_m,
                                    method="fast")
        errs.append(fix.position_m - t)
    c = np.cov(np.array(errs)[:, :2].T)
    mc = 3 * np.sqrt(np.linalg.eigvalsh(c).max())
    assert mc == pytest.approx(s3[0], rel=0.12)


def test_grid_defaults_and_bad_bounds(hall):
    _, res, a, cov = hall
    g = heatmap.heatmap_grid(res)
    assert 150 <= max(g.x_m.size, g.y_m.size) <= 300
    assert g.z_m == pytest.approx(np.median([res.position(d)[2] for d, r in
                                             zip(res.ids, res.roles) if r == "tag"]))
    assert g.radio_range_m == pytest.approx(res.max_range_m)
    with pytest.raises(InputError, match="X0 < X1"):
        heatmap.grid(a, cov, 0.05, 1.0, (5, 1, 0, 1), 0.1)
    with pytest.raises(InputError, match="step"):
        heatmap.grid(a, cov, 0.05, 1.0, (0, 1, 0, 1), -0.1)


def test_anchor_ellipsoids_are_three_sigma_axes(hall):
    _, res, _, _ = hall
    for e in heatmap.anchor_ellipsoids(res):
        w = np.linalg.eigvalsh(res.marginal(e.id))[::-1]
        assert np.allclose(e.semi_axes_m, 3 * np.sqrt(np.clip(w, 0, None)), rtol=1e-8)
        wxy = np.linalg.eigvalsh(res.marginal(e.id)[:2, :2])[::-1]
        assert np.allclose(e.xy_semi_axes_m, 3 * np.sqrt(np.clip(wxy, 0, None)), rtol=1e-8)
