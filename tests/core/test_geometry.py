"""Geometry helpers against constructed truth."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.core.topology import geometry as geo


def _rotation(rng):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def test_kabsch_recovers_a_rigid_motion_and_its_mirror():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(6, 3)) * 5
    rot, t = _rotation(rng), rng.normal(size=3)
    dst = src @ rot.T + t
    r, tt = geo.kabsch(src, dst)
    assert np.allclose(r, rot) and np.allclose(tt, t)
    mirror = np.diag([1.0, 1.0, -1.0])
    r2, t2 = geo.kabsch(src, dst @ mirror.T, reflect=True)
    assert np.linalg.det(r2) == pytest.approx(-1.0)
    assert np.allclose(src @ r2.T + t2, dst @ mirror.T, atol=1e-9)


def test_plane_fit_and_reflection():
    rng = np.random.default_rng(2)
    pts = np.column_stack([rng.uniform(0, 10, 20), rng.uniform(0, 8, 20), np.full(20, 3.0)])
    pl = geo.fit_plane(pts)
    assert np.allclose(pl.normal, [0, 0, 1]) and pl.rms_m < 1e-12
    assert np.allclose(pl.reflect([[1.0, 2.0, 1.0]]), [[1.0, 2.0, 5.0]])
    line = np.column_stack([np.arange(5.0), 2 * np.arange(5.0), np.zeros(5)])
    assert geo.fit_plane(line).spread_m[1] < 1e-12      # collinear points


def test_classical_mds_is_exact_for_euclidean_distances():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(9, 3)) * 4
    d = np.linalg.norm(x[:, None] - x[None], axis=2)
    y, w = geo.classical_mds(d, 3)
    assert np.allclose(np.linalg.norm(y[:, None] - y[None], axis=2), d, atol=1e-8)
    assert abs(w[3]) < 1e-8


def test_smacof_fits_the_measured_pairs_only():
    rng = np.random.default_rng(4)
    x = rng.uniform(0, 10, (12, 2))
    d = np.linalg.norm(x[:, None] - x[None], axis=2)
    w = (rng.uniform(size=d.shape) < 0.7).astype(float)
    w = np.triu(w, 1)
    w = w + w.T
    start = x + rng.normal(0, 0.8, x.shape)
    y = geo.smacof(np.where(w > 0, d, 99.0), w, start, iterations=3000, tol=1e-12)
    dy = np.linalg.norm(y[:, None] - y[None], axis=2)
    assert np.abs((dy - d)[w > 0]).max() < 1e-3


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000))
def test_lower_bound_completion_never_exceeds_the_true_distance(seed):
    rng = np.random.default_rng(seed)
    x = rng.uniform(0, 20, (10, 3))
    d = np.linalg.norm(x[:, None] - x[None], axis=2)
    known = rng.uniform(size=d.shape) < 0.6
    known = np.triu(known, 1)
    known = known | known.T
    comp = geo.complete_lower_bound(d, known)
    fill = ~known & np.isfinite(comp) & ~np.eye(10, dtype=bool)
    assert np.all(comp[fill] <= d[fill] + 1e-9)
    assert np.array_equal(comp[known], d[known])


def test_multilateration_takes_the_side_below_the_anchors():
    a = np.array([[0, 0, 3.0], [10, 0, 3.0], [10, 8, 3.0], [0, 8, 3.0], [5, 0, 3.0]])
    truth = np.array([[3.0, 2.0, 1.0], [7.0, 6.0, 1.5]])
    r = np.linalg.norm(truth[:, None] - a[None], axis=2)
    x = geo.multilaterate(np.repeat(a[None], 2, 0), r, np.ones(r.shape, dtype=bool))
    assert np.allclose(x, truth, atol=1e-6)


def test_ellipsoid_axes_are_k_sigma_along_the_eigenvectors():
    c = np.diag([0.04, 0.01, 0.0025])
    lengths, dirs = geo.ellipsoid_axes(c[None], k=3.0)
    assert np.allclose(lengths[0], [0.6, 0.3, 0.15])
    assert np.allclose(np.abs(dirs[0]), np.eye(3))


def test_rigid_modes_leave_distances_unchanged():
    rng = np.random.default_rng(5)
    x = rng.normal(size=(7, 3))
    g = geo.rigid_modes(x)
    d0 = np.linalg.norm(x[:, None] - x[None], axis=2)
    for k in range(6):
        y = x + 1e-6 * g[:, :, k]
        d1 = np.linalg.norm(y[:, None] - y[None], axis=2)
        assert np.abs(d1 - d0).max() < 1e-10
