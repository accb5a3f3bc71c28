"""The block normal equations (tags eliminated by Schur complement) against dense algebra:
the dense J'WJ built from a finite-difference Jacobian of the residual function."""

import numpy as np
import pytest

from app.core.topology import covariance as cov
from app.core.topology import nls
from app.core.topology import schur_groups
from tests.fixtures import scenarios
from app.core.topology.data import pair_table


def _model(sc, offset=False):
    rd = sc.ranges
    ids = rd.device_ids
    p = pair_table(rd)
    dev, coord, val, _ = sc.survey.coordinates(ids)
    n = len(ids)
    m = nls.Model(n=n, pair_p=p.i, pair_q=p.j, pair_r_m=p.median_m,
                  pair_sigma_m=np.full(p.size, 0.05), sv_dev=dev,
                  sv_coord=coord, sv_value_m=val,
                  sv_sigma_m=np.full(len(dev), 0.01), free=np.ones((n, 3), dtype=bool),
                  eliminate=rd.is_tag.copy(), offset=offset)
    truth = np.array([sc.position(d) for d in ids])
    return m, truth


def _dense(m, x, b, weight):
    n = m.n
    th = np.r_[x.ravel(), [b] if m.offset else []]

    def res(t):
        return nls.linearise(m, t[:3 * n].reshape(n, 3), t[3 * n] if m.offset else 0.0).s

    h = 1e-6
    jac = np.array([(res(th + h * e) - res(th - h * e)) / (2 * h) for e in np.eye(th.size)]).T
    return jac, jac.T @ (weight[:, None] * jac)


@pytest.mark.parametrize("offset", [False, True])
@pytest.mark.parametrize("path", ["dense", "blocks", "tiled", "tiled-groups"])
def test_schur_covariance_leverage_and_step_match_dense(offset, path, monkeypatch):
    if path != "dense":
        monkeypatch.setattr(cov, "_DENSE_UP_TO", 0)
    if path.startswith("tiled"):
        monkeypatch.setattr(cov, "_SPARSE_ABOVE", 0)
    if path == "tiled-groups":
        monkeypatch.setattr(schur_groups, "GROUP_TAGS", 2)     # many groups sharing anchors
    sc = scenarios.hall(11, survey="corners+heights")
    m, truth = _model(sc, offset)
    rng = np.random.default_rng(0)
    x = truth + rng.normal(0, 0.05, truth.shape)
    b = 0.03 if offset else 0.0
    w = np.ones(m.n_obs)
    w[[3, 17, m.n_pairs + 2]] = 0.0          # two inactive ranges and one survey coordinate
    lin = nls.linearise(m, x, b)
    neq = cov.build(lin, w)
    c = cov.covariance(neq)
    jac, n_dense = _dense(m, x, b, w)
    inv = np.linalg.inv(n_dense)
    lay = m.layout()
    anchors = np.flatnonzero(~sc.ranges.is_tag)
    k_idx = np.r_[lay["kcol"][anchors].ravel(), [lay["off"]] if offset else []].astype(int)
    d_idx = np.r_[(3 * anchors[:, None] + np.arange(3)).ravel(),
                  [3 * m.n] if offset else []].astype(int)
    assert np.allclose(c.cov_kk[np.ix_(k_idx, k_idx)], inv[np.ix_(d_idx, d_idx)],
                       rtol=1e-6, atol=1e-12)
    for t in np.flatnonzero(sc.ranges.is_tag):
        blk = c.cov_e[lay["eblk"][t]]
        assert np.allclose(blk, inv[3 * t:3 * t + 3, 3 * t:3 * t + 3], rtol=1e-6, atol=1e-12)
    h = np.einsum("ij,jk,ik->i", jac, inv, jac)     # j' N^-1 j, inactive rows too
    assert np.allclose(c.leverage, h, rtol=1e-5, atol=1e-9)
    d_k, d_e = cov.solve_step(neq)
    full = -np.linalg.solve(n_dense, jac.T @ (w * lin.s))
    tags = np.flatnonzero(sc.ranges.is_tag)
    assert np.allclose(d_e, full.reshape(-1)[: 3 * m.n].reshape(m.n, 3)[tags], atol=1e-8)


@pytest.mark.parametrize("dense", [True, False])
def test_leverages_of_active_ranges_sum_to_the_parameter_count(dense, monkeypatch):
    """Trace of the hat matrix = number of parameters (a check independent of the dense
    inverse: sum h_i over active rows equals rank of J)."""
    if not dense:
        monkeypatch.setattr(cov, "_DENSE_UP_TO", 0)
    sc = scenarios.hall(5)
    m, truth = _model(sc)
    lin = nls.linearise(m, truth)
    c = cov.covariance(cov.build(lin, np.ones(m.n_obs)))
    assert c.leverage.sum() == pytest.approx(3 * m.n, rel=1e-9)
    assert np.all((c.leverage > 0) & (c.leverage < 1))


@pytest.mark.parametrize("offset", [False, True])
def test_tiled_schur_term_equals_the_sparse_product(offset, monkeypatch):
    """The grouped dense products give N_KE M N_EK of the former one-sparse-product form,
    for groups of every size (a group of 3 leaves a remainder group)."""
    monkeypatch.setattr(cov, "_DENSE_UP_TO", 0)
    sc = scenarios.hall(11, survey="corners+heights")
    m, truth = _model(sc, offset)
    lin = nls.linearise(m, truth + np.random.default_rng(1).normal(0, 0.05, truth.shape), 0.0)
    neq = cov.build(lin, np.ones(m.n_obs))
    inv = cov._block_inverse(neq.n_ee)
    ref = schur_groups.schur_term_sparse(lin, neq.link_w, inv)
    assert np.abs(ref).max() > 0
    for group in (1, 3, 1000):
        monkeypatch.setattr(schur_groups, "GROUP_TAGS", group)
        schur_groups._plans.clear()
        got = schur_groups.schur_term(lin, neq.link_w, inv)
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12 * np.abs(ref).max())
