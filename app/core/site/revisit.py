"""The revisit: have anchors moved since the commissioning? (paper: SLAC, world frame kept)

Months later the anchors range to each other again. Each link's mean range is compared with
the distance between the stored positions; the difference, normalised by the link's range
sigma and the stored positions' uncertainty along the link (their joint covariance), is
N(0, 1) for an intact site. An anchor that moved spoils every link it has, the others only
their link to it, so the anchors are tested one at a time: the one whose links' chi-square
is least likely is named moved when its p-value is below ``alpha`` divided by the number
of anchors still tested (Bonferroni), its links are set aside, and the rest is tested again.

Moved anchors are located again from their ranges to the unmoved ones, which are held at
their stored positions (so the world frame does not change); where the anchors' heights
hardly differ the ranges do not fix a height, so the stored height is kept as a prior with
``height_std_m``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2 as chi2_dist

#: Family-wise false alarm probability of the moved-anchor test.
ALPHA = 1e-3
#: Prior std of a moved anchor's height around the stored one [m] (anchors stay mounted at
#: about their height; the ranges between nearly coplanar anchors barely see it).
HEIGHT_STD_M = 0.05


@dataclass(frozen=True)
class Link:
    """Mean range between anchors i and j [m] with its sigma [m] (n ranges behind it)."""

    i: int
    j: int
    range_m: float
    std_m: float
    n: int = 1


@dataclass(frozen=True)
class AnchorTest:
    """One anchor's test: its links, chi-square, p-value, verdict and (if moved) the move."""

    id: str
    links: int
    chi2: float
    p_value: float
    moved: bool
    move_m: float = math.nan
    position_m: tuple[float, float, float] = (math.nan,) * 3
    covariance_m2: tuple = ()
    worst_link: str = ""
    worst_residual_m: float = math.nan


def _residuals(pos, cov, links):
    """(r - |pi - pj|) and its sigma per link."""
    out = []
    for L in links:
        d = pos[L.i] - pos[L.j]
        dist = float(np.linalg.norm(d))
        u = d / dist
        bi, bj = slice(3 * L.i, 3 * L.i + 3), slice(3 * L.j, 3 * L.j + 3)
        var = u @ (cov[bi, bi] + cov[bj, bj] - cov[bi, bj] - cov[bj, bi]) @ u
        out.append((L.range_m - dist, math.sqrt(L.std_m ** 2 + max(var, 0.0))))
    return out


def moved_anchors(ids, positions_m, cov_m2, links, *, alpha: float = ALPHA
                 ) -> tuple[list[int], dict[int, tuple[int, float, float, int, float]]]:
    """Indices of the moved anchors and, per anchor, (links, chi2, p, worst link, residual)."""
    pos = np.asarray(positions_m, dtype=float).reshape(-1, 3)
    cov = np.asarray(cov_m2, dtype=float)
    links = list(links)
    res = _residuals(pos, cov, links)
    moved: list[int] = []
    stats: dict[int, tuple] = {}
    while True:
        active = [(L, e, s) for L, (e, s) in zip(links, res) if L.i not in moved and L.j not in moved]
        best = None
        stats = {}
        for k in range(len(pos)):
            if k in moved:
                continue
            mine = [(L, e, s) for L, e, s in active if k in (L.i, L.j)]
            if not mine:
                continue
            c2 = float(sum((e / s) ** 2 for _, e, s in mine))
            p = float(chi2_dist.sf(c2, len(mine)))
            w = max(mine, key=lambda t: abs(t[1] / t[2]))
            other = w[0].j if w[0].i == k else w[0].i
            stats[k] = (len(mine), c2, p, other, w[1])
            if best is None or p < best[1] or (p == best[1] and c2 > stats[best[0]][1]):
                best = (k, p)
        tested = len(stats)
        if best is None or tested < 4 or not best[1] < alpha / tested:
            return moved, stats
        moved.append(best[0])


def relocate(k: int, positions_m, cov_m2, links, held, *, height_std_m: float = HEIGHT_STD_M,
             max_iter: int = 50) -> tuple[np.ndarray, np.ndarray]:
    """Position (3,) and covariance (3, 3) of anchor k from its links to the ``held`` anchors
    (at their stored positions, their covariance in each link's sigma) and the height prior."""
    pos = np.asarray(positions_m, dtype=float).reshape(-1, 3)
    cov = np.asarray(cov_m2, dtype=float)
    obs = []
    for L in links:
        other = L.j if L.i == k else L.i if L.j == k else None
        if other is None or other not in held:
            continue
        c = cov[3 * other:3 * other + 3, 3 * other:3 * other + 3]
        obs.append((pos[other], L.range_m, L.std_m, c))
    if len(obs) < 3:
        raise ValueError(f"anchor {k}: ranges to {len(obs)} unmoved anchors; at least 3 needed")
    p = pos[k].copy()
    z0 = pos[k, 2]
    for _ in range(max_iter):
        rows, res = [], []
        for a, r, s, c in obs:
            d = p - a
            dist = float(np.linalg.norm(d))
            u = d / dist
            sig = math.sqrt(s ** 2 + max(float(u @ c @ u), 0.0))
            rows.append(u / sig)
            res.append((r - dist) / sig)
        rows.append(np.array([0.0, 0.0, 1.0 / height_std_m]))
        res.append((z0 - p[2]) / height_std_m)
        j, e = np.array(rows), np.array(res)
        step = np.linalg.lstsq(j, e, rcond=None)[0]
        p = p + step
        if np.max(np.abs(step)) < 1e-7:
            break
    return p, np.linalg.inv(j.T @ j)
