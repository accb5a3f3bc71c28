"""Synthetic sites with ground truth for tests and benchmarks.

``hall``: the 20 x 15 x 3 m hall of the field findings: 8 anchors (4 corners, 4 mid-walls)
at 2.5-3.2 m, tag stops at 0.8-1.5 m, every anchor-anchor and anchor-tag pair within radio
range ranged, Gaussian noise, optional NLOS outliers (+0.3..+1.5 m on a fraction of pairs:
every row of an NLOS pair carries the same excess), 4 surveyed corners.
``industrial``: a realistic NLOS-heavy site (per-link errors, tag stops at one height, a flat
survey, anchors below the tags, 2-140 rows per link).
``warehouse``: 200 anchors on a jittered 10 m grid over 200 x 100 m at 6-8 m, tag stops,
30 m radio range, 4 surveyed corners.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.core.ranging_data import RangeData, Survey


@dataclass(frozen=True, eq=False)
class Scenario:
    """A synthetic site: ``truth_m`` (n, 3) true positions in the order of ``ids``;
    ``ranges`` and ``survey`` as measured; ``nlos_pairs`` the set of (from, to) ids whose
    ranges carry an NLOS excess; ``excess_m`` that excess per NLOS pair."""

    name: str
    ids: tuple[str, ...]
    is_tag: np.ndarray
    truth_m: np.ndarray
    ranges: RangeData
    survey: Survey | None
    sigma_uwb_m: float
    sigma_ga_m: float
    radio_range_m: float
    nlos_pairs: frozenset
    excess_m: dict

    def position(self, device_id: str) -> np.ndarray:
        return self.truth_m[self.ids.index(device_id)]


def _measure(rng: np.random.Generator, ids: list[str], truth: np.ndarray, is_tag: np.ndarray,
             sigma: float, radio: float, nlos_fraction: float, repeats: int,
             tag_tag: bool = False) -> tuple[RangeData, frozenset, dict]:
    n = len(ids)
    i, j = np.triu_indices(n, 1)
    keep = ~(is_tag[i] & is_tag[j]) if not tag_tag else np.ones(i.size, dtype=bool)
    i, j = i[keep], j[keep]
    d = np.linalg.norm(truth[i] - truth[j], axis=1)
    inr = d <= radio
    i, j, d = i[inr], j[inr], d[inr]
    n_nlos = int(round(nlos_fraction * i.size))
    bad = rng.choice(i.size, size=n_nlos, replace=False) if n_nlos else np.zeros(0, dtype=int)
    extra = np.zeros(i.size)
    extra[bad] = rng.uniform(0.3, 1.5, size=n_nlos)
    # anchors initiate towards tags: "from" is the anchor
    fi = np.where(is_tag[i], j, i)
    ti = np.where(is_tag[i], i, j)
    fi, ti = np.repeat(fi, repeats), np.repeat(ti, repeats)
    r = np.repeat(d + extra, repeats) + rng.normal(0.0, sigma, size=fi.size)
    r = np.maximum(r, 0.01)
    ranges = RangeData.from_rows([ids[k] for k in fi], [ids[k] for k in ti], r,
                                 source="<synthetic ranges>")
    nlos = frozenset((ids[fi0], ids[ti0]) for fi0, ti0 in
                     zip(np.where(is_tag[i], j, i)[bad], np.where(is_tag[i], i, j)[bad]))
    excess = {(ids[a], ids[b]): float(e) for a, b, e in
              zip(np.where(is_tag[i], j, i)[bad], np.where(is_tag[i], i, j)[bad], extra[bad])}
    return ranges, nlos, excess


def _survey(rng: np.random.Generator, ids: list[str], truth: np.ndarray, which: list[int],
            sigma_ga: float, heights: list[int] = ()) -> Survey:
    rows, xyz = [], []
    for k in which:
        rows.append(ids[k])
        xyz.append(truth[k] + rng.normal(0.0, sigma_ga, 3))
    for k in heights:
        rows.append(ids[k])
        xyz.append([np.nan, np.nan, truth[k, 2] + rng.normal(0.0, sigma_ga)])
    return Survey.from_rows(rows, np.array(xyz), np.full(len(rows), sigma_ga),
                            source="<synthetic survey>")


def hall(seed: int, nlos_fraction: float = 0.0, sigma_m: float = 0.05, n_tags: int = 10,
         repeats: int = 1, sigma_ga_m: float = 0.01, radio_range_m: float = 30.0,
         survey: str = "corners", same_corner_height: bool = False) -> Scenario:
    """The hall of the field findings (see module docstring).

    ``survey``: ``"corners"`` (4 corner anchors, x y z), ``"corners+heights"`` (plus the
    heights of the other 4) or ``"none"``. ``same_corner_height`` mounts the 4 surveyed
    corners at exactly one height (the mirror-risk case).
    """
    rng = np.random.default_rng(seed)
    nominal = np.array([[0.3, 0.4], [19.7, 0.4], [19.7, 14.6], [0.3, 14.6],
                        [10.0, 0.3], [19.7, 7.5], [10.0, 14.7], [0.3, 7.5]])
    xy = nominal + rng.uniform(-0.3, 0.3, nominal.shape)
    xy[:, 0] = np.clip(xy[:, 0], 0.1, 19.9)
    xy[:, 1] = np.clip(xy[:, 1], 0.1, 14.9)
    z = rng.uniform(2.5, 3.2, 8)
    if same_corner_height:
        z[:4] = rng.uniform(2.5, 3.2)
    anchors = np.column_stack([xy, z])
    tags = np.column_stack([rng.uniform(1.5, 18.5, n_tags), rng.uniform(1.5, 13.5, n_tags),
                            rng.uniform(0.8, 1.5, n_tags)])
    ids = [f"A{k + 1}" for k in range(8)] + [f"T{k + 1}" for k in range(n_tags)]
    truth = np.vstack([anchors, tags])
    is_tag = np.array([False] * 8 + [True] * n_tags)
    ranges, nlos, excess = _measure(rng, ids, truth, is_tag, sigma_m, radio_range_m,
                                    nlos_fraction, repeats)
    sv = None
    if survey != "none":
        sv = _survey(rng, ids, truth, [0, 1, 2, 3], sigma_ga_m,
                     heights=[4, 5, 6, 7] if survey == "corners+heights" else [])
    return Scenario(name="hall", ids=tuple(ids), is_tag=is_tag, truth_m=truth, ranges=ranges,
                    survey=sv, sigma_uwb_m=sigma_m, sigma_ga_m=sigma_ga_m,
                    radio_range_m=radio_range_m, nlos_pairs=nlos, excess_m=excess)


def warehouse(seed: int, n_tags: int = 400, nlos_fraction: float = 0.05, sigma_m: float = 0.05,
              sigma_ga_m: float = 0.01, radio_range_m: float = 30.0) -> Scenario:
    """200 anchors over 200 x 100 m (10 m grid, +-1.5 m jitter, 6-8 m high), ``n_tags`` stops
    at 0.8-1.5 m, 30 m radio range, 4 surveyed corner anchors."""
    rng = np.random.default_rng(seed)
    gx, gy = np.meshgrid(np.arange(20) * 10.0 + 5.0, np.arange(10) * 10.0 + 5.0)
    xy = np.column_stack([gx.ravel(), gy.ravel()]) + rng.uniform(-1.5, 1.5, (200, 2))
    anchors = np.column_stack([xy, rng.uniform(6.0, 8.0, 200)])
    tags = np.column_stack([rng.uniform(2.0, 198.0, n_tags), rng.uniform(2.0, 98.0, n_tags),
                            rng.uniform(0.8, 1.5, n_tags)])
    ids = [f"A{k + 1}" for k in range(200)] + [f"T{k + 1}" for k in range(n_tags)]
    truth = np.vstack([anchors, tags])
    is_tag = np.array([False] * 200 + [True] * n_tags)
    ranges, nlos, excess = _measure(rng, ids, truth, is_tag, sigma_m, radio_range_m,
                                    nlos_fraction, 1)
    corners = [0, 19, 180, 199]
    sv = _survey(rng, ids, truth, corners, sigma_ga_m)
    return Scenario(name="warehouse", ids=tuple(ids), is_tag=is_tag, truth_m=truth,
                    ranges=ranges, survey=sv, sigma_uwb_m=sigma_m, sigma_ga_m=sigma_ga_m,
                    radio_range_m=radio_range_m, nlos_pairs=nlos, excess_m=excess)


def industrial(seed: int, n_anchors: int = 16, n_tags: int = 14, nlos_fraction: float = 0.25,
               link_sigma_m: float = 0.065, row_sigma_m: float = 0.026,
               tag_height_m: float = 1.5, sigma_ga_m: float = 0.01,
               radio_range_m: float = 40.0) -> Scenario:
    """A realistic NLOS-heavy industrial site (issue 9), modelled on real halls.

    36 x 24 m; ``n_anchors`` anchors on walls and pillars, most at 2.4-4.5 m but a quarter at
    0.3-1.3 m (below the tag stops); 4 surveyed anchors nearly coplanar (heights within
    +-0.08 m); ``n_tags`` tag stops all at ``tag_height_m`` (a tripod). Errors are per link:
    every link has a persistent bias N(0, ``link_sigma_m``) (multipath, antenna delays), a
    fraction ``nlos_fraction`` of links is NLOS with +0.3..3 m excess (log-uniform), 4 % of
    links carry a small hidden excess +0.12..0.25 m that the geometry cannot reveal (counted
    as NLOS); each link has 2-140 rows (log-uniform) scattering by ``row_sigma_m`` about the
    link's value. ``nlos_pairs`` holds every link with an excess (the truly good links are the
    others).
    """
    rng = np.random.default_rng(seed)
    w, h = 36.0, 24.0
    per_side = np.array_split(np.arange(n_anchors), 4)
    xy = []
    for side, idx in enumerate(per_side):
        u = (np.arange(idx.size) + rng.uniform(0.2, 0.8, idx.size)) / idx.size
        if side == 0:
            xy += [[w * a, 0.3] for a in u]
        elif side == 1:
            xy += [[w - 0.3, h * a] for a in u]
        elif side == 2:
            xy += [[w * (1 - a), h - 0.3] for a in u]
        else:
            xy += [[0.3, h * (1 - a)] for a in u]
    xy = np.array(xy)
    # a few pillar anchors inside the hall
    inner = rng.choice(n_anchors, size=max(1, n_anchors // 6), replace=False)
    xy[inner] = np.column_stack([rng.uniform(8, w - 8, inner.size), rng.uniform(6, h - 6, inner.size)])
    z = rng.uniform(2.4, 4.5, n_anchors)
    surveyed = [0, per_side[1][0], per_side[2][0], per_side[3][0]]
    base = rng.uniform(2.8, 3.6)
    z[surveyed] = base + rng.uniform(-0.08, 0.08, 4)
    others = np.setdiff1d(np.arange(n_anchors), surveyed)
    low = rng.choice(others, size=max(1, n_anchors // 4), replace=False)
    z[low] = rng.uniform(0.3, 1.3, low.size)
    anchors = np.column_stack([xy, z])
    tags = np.column_stack([rng.uniform(3.0, w - 3.0, n_tags), rng.uniform(3.0, h - 3.0, n_tags),
                            np.full(n_tags, tag_height_m)])
    ids = [f"A{k + 1}" for k in range(n_anchors)] + [f"T{k + 1}" for k in range(n_tags)]
    truth = np.vstack([anchors, tags])
    is_tag = np.array([False] * n_anchors + [True] * n_tags)
    n = len(ids)
    i, j = np.triu_indices(n, 1)
    keep = ~(is_tag[i] & is_tag[j])
    i, j = i[keep], j[keep]
    d = np.linalg.norm(truth[i] - truth[j], axis=1)
    inr = d <= radio_range_m
    i, j, d = i[inr], j[inr], d[inr]
    m = i.size
    bias = rng.normal(0.0, link_sigma_m, m)
    kind = rng.uniform(size=m)
    nlos = kind < nlos_fraction
    hidden = (kind >= nlos_fraction) & (kind < nlos_fraction + 0.04)
    extra = np.zeros(m)
    extra[nlos] = np.exp(rng.uniform(np.log(0.3), np.log(3.0), int(nlos.sum())))
    extra[hidden] = rng.uniform(0.12, 0.25, int(hidden.sum()))
    rows = np.round(np.exp(rng.uniform(np.log(2), np.log(140), m))).astype(int)
    fi = np.where(is_tag[i], j, i)
    ti = np.where(is_tag[i], i, j)
    # links come in either direction, rows interleaved as a recorder would log them
    flip = rng.uniform(size=m) < 0.3
    fi, ti = np.where(flip, ti, fi), np.where(flip, fi, ti)
    link = np.repeat(np.arange(m), rows)
    r = (d + bias + extra)[link] + rng.normal(0.0, row_sigma_m, link.size)
    r = np.maximum(r, 0.01)
    # first-path attenuation of NLOS links (about 10 dB) in rssi - fp; LOS ~2 dB
    order = rng.permutation(link.size)
    link, r = link[order], r[order]
    ranges = RangeData.from_rows([ids[k] for k in fi[link]], [ids[k] for k in ti[link]], r,
                                 source="<synthetic ranges>")
    bad = np.flatnonzero(nlos | hidden)
    nl = frozenset((ids[fi[k]], ids[ti[k]]) for k in bad)
    excess = {(ids[fi[k]], ids[ti[k]]): float(extra[k]) for k in bad}
    sv = _survey(rng, ids, truth, [int(k) for k in surveyed], sigma_ga_m)
    return Scenario(name="industrial", ids=tuple(ids), is_tag=is_tag, truth_m=truth,
                    ranges=ranges, survey=sv, sigma_uwb_m=float(np.hypot(row_sigma_m,
                                                                          link_sigma_m)),
                    sigma_ga_m=sigma_ga_m, radio_range_m=radio_range_m, nlos_pairs=nl,
                    excess_m=excess)
