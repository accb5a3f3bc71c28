"""The moved-anchor test (app.core.site.revisit) against a synthetic hall's truth."""

from __future__ import annotations

import numpy as np

from app.core.site import revisit as rv
from tests.fixtures import scenarios

SIGMA_M = 0.01  # a link's mean range (hundreds of ranges averaged)
POS_SIGMA_M = 0.005  # the stored positions' uncertainty


def _site(seed, move=None):
    sc = scenarios.hall(seed, survey="none")
    ids = [d for d, t in zip(sc.ids, sc.is_tag) if not t]
    truth = np.array([sc.position(d) for d in ids])
    rng = np.random.default_rng(seed + 100)
    stored = truth + rng.normal(0.0, POS_SIGMA_M, truth.shape)
    cov = POS_SIGMA_M ** 2 * np.eye(3 * len(ids))
    now = truth.copy()
    if move is not None:
        k, delta = move
        now[k] += delta
    links = []
    for i in range(len(ids)):
        for j in range(i + 1, len(ids)):
            d = np.linalg.norm(now[i] - now[j])
            links.append(rv.Link(i, j, d + rng.normal(0.0, SIGMA_M), SIGMA_M, 200))
    return ids, truth, stored, cov, now, links


def test_an_intact_site_is_intact_on_nearly_every_seed():
    alarms = 0
    for seed in range(200):
        ids, _, stored, cov, _, links = _site(seed)
        moved, _ = rv.moved_anchors(ids, stored, cov, links)
        alarms += bool(moved)
    assert alarms <= 10  # >= 95 % intact (alpha 1e-3 expects none or one)


def test_one_moved_anchor_is_named_alone_and_located_again():
    for seed in range(20):
        rng = np.random.default_rng(seed)
        k = int(rng.integers(8))
        angle = rng.uniform(0, 2 * np.pi)
        delta = 0.4 * np.array([np.cos(angle), np.sin(angle), 0.0])
        ids, truth, stored, cov, now, links = _site(seed, (k, delta))
        moved, _ = rv.moved_anchors(ids, stored, cov, links)
        assert moved == [k], (seed, moved)
        held = [i for i in range(len(ids)) if i != k]
        p, c = rv.relocate(k, stored, cov, links, held)
        assert np.linalg.norm(p - now[k]) < 0.1
        # the size of the move is what happened
        assert abs(np.linalg.norm(p - stored[k]) - 0.4) < 0.1
        assert c.shape == (3, 3) and np.all(np.linalg.eigvalsh(c) > 0)
