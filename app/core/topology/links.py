"""Link-level noise model of topology discovery: one robust value per link.

Real range errors are per link: repeated rows of one link scatter by a few centimetres while
the links themselves are off by a persistent multipath and antenna-delay error of about
10 cm (and NLOS links by much more). Treating repeated rows as independent observations of
the pair weights a link by its row count (2-140 rows: 70:1) and trusts a 140-row mean to
millimetres. Here each link is one observation:

* value: the Hodges-Lehmann estimate of its rows (median of the pairwise means; robust to
  the odd reflected row, as efficient as the mean for Gaussian rows); the inverse-variance
  weighted mean where rows carry their own ``std_m``;
* variance: ``a_p + b^2`` with ``a_p = sigma_row^2 / rows`` (or the weighted mean's variance
  from ``std_m``) and ``b`` the link-to-link sigma, estimated from the residuals;
* ``sigma_row``: the given ``--sigma-uwb``, else the pooled scatter of repeated rows about
  their link's value (0 when every link has one row: then ``b`` is the whole range sigma).

``b`` is estimated two ways: for the outlier test from the line-of-sight side of the
residuals only (NLOS only lengthens a range, so the short side is not inflated by the
outliers still in the set), and classically from the inliers for the covariance.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.core.topology.data import Pairs, RangeData

#: Above this many rows a link's value is the median (Hodges-Lehmann costs rows^2).
HL_MAX_ROWS = 400
#: Smallest link sigma [m] (a link of identical rows must not get infinite weight).
MIN_SIGMA_M = 1e-4
#: Normal consistency of the median absolute deviation.
MAD_TO_SIGMA = 1.4826


@dataclass(frozen=True, eq=False)
class Links:
    """One observation per pair of :class:`Pairs`.

    value_m : (P,) the link's range [m]. base_var_m2 : (P,) the variance of that value from
    row noise alone (``a_p``) [m^2]. row_sigma_m : the row sigma used for default rows [m].
    own : (P,) True where the pair's rows carry their own std_m. repeats : True when some
    link without own std_m has more than one row (the row scatter is measurable).
    """

    value_m: np.ndarray
    base_var_m2: np.ndarray
    row_sigma_m: float
    own: np.ndarray
    repeats: bool

    def sigma(self, b_m: float) -> np.ndarray:
        """Per-link sigma [m] with link-to-link sigma ``b_m``."""
        return np.maximum(np.sqrt(self.base_var_m2 + b_m ** 2), MIN_SIGMA_M)


def hodges_lehmann(values: np.ndarray) -> float:
    """Median of the pairwise (Walsh) means of ``values`` (including each value itself)."""
    v = np.asarray(values, dtype=float)
    if v.size <= 2:
        return float(v.mean())
    if v.size > HL_MAX_ROWS:
        return float(np.median(v))
    i, j = np.triu_indices(v.size)
    return float(np.median(0.5 * (v[i] + v[j])))


def link_values(data: RangeData, pairs: Pairs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per pair: robust value [m] (Hodges-Lehmann of default rows, weighted mean where rows
    carry std_m), the variance of the weighted mean from std_m [m^2] (NaN for default pairs)
    and the rows' scatter about the value: sum of squared deviations [m^2]."""
    p = pairs.size
    order = np.argsort(pairs.row_pair, kind="stable")
    starts = np.concatenate([[0], np.cumsum(pairs.count)[:-1]])
    r = data.range_m[order]
    value = np.bincount(pairs.row_pair, weights=data.range_m, minlength=p) / pairs.count
    for k in np.flatnonzero(pairs.all_default & (pairs.count > 2)):
        value[k] = hodges_lehmann(r[starts[k]:starts[k] + pairs.count[k]])
    own_var = np.full(p, np.nan)
    own = ~pairs.all_default
    if own.any():
        s = np.where(np.isnan(data.std_m), np.nanmedian(data.std_m), data.std_m)
        w = 1.0 / s ** 2
        sw = np.bincount(pairs.row_pair, weights=w, minlength=p)
        swr = np.bincount(pairs.row_pair, weights=w * data.range_m, minlength=p)
        value[own] = swr[own] / sw[own]
        own_var[own] = 1.0 / sw[own]
    dev2 = np.bincount(pairs.row_pair, weights=(data.range_m - value[pairs.row_pair]) ** 2,
                       minlength=p)
    return value, own_var, dev2


def build(data: RangeData, pairs: Pairs, sigma_row_m: float | None) -> Links:
    """The link model for ``data``: ``sigma_row_m`` given (``--sigma-uwb``) or None (the
    pooled scatter of repeated rows about their link's value)."""
    value, own_var, dev2 = link_values(data, pairs)
    use = pairs.all_default
    dof = int(np.sum(np.where(use, pairs.count - 1, 0)))
    repeats = dof > 0
    if sigma_row_m is not None:
        row = float(sigma_row_m)
    elif repeats:
        row = float(np.sqrt(np.sum(dev2[use]) / dof))
    else:
        row = 0.0
    base = np.where(use, row ** 2 / pairs.count, own_var)
    return Links(value_m=value, base_var_m2=base, row_sigma_m=row, own=~use, repeats=repeats)


def _solve_b(fun, lo: float = 0.0, hi: float = 100.0) -> float:
    """Root of a decreasing function of b [m] on [lo, hi] by bisection (lo if fun(lo) <= 0)."""
    if fun(lo) <= 0.0:
        return lo
    if fun(hi) > 0.0:
        return hi
    # bisection in the logarithm: b is wanted to 0.1 % whatever its size
    a, z = np.log(max(lo, 1e-6)), np.log(hi)
    if fun(float(np.exp(a))) <= 0.0:
        return float(np.exp(a))
    while z - a > 1e-3:
        mid = 0.5 * (a + z)
        if fun(float(np.exp(mid))) > 0.0:
            a = mid
        else:
            z = mid
    return float(np.exp(0.5 * (a + z)))


def classical_b(e_m: np.ndarray, base_var: np.ndarray, one_h: np.ndarray) -> float:
    """Link sigma b [m] with sum e^2 / (a + b^2) = sum (1 - h) (the inliers' chi2 equals its
    redundancy)."""
    red = float(np.sum(one_h))
    if red <= 0.5 or e_m.size < 2:
        return float("nan")
    return max(_solve_b(lambda b: float(np.sum(e_m ** 2 / (base_var + b * b + 1e-12))) - red),
               MIN_SIGMA_M)


def los_side_rms_b(e_m: np.ndarray, base_var: np.ndarray, one_h: np.ndarray) -> float:
    """Link sigma b [m] from the line-of-sight side, classically: the short residuals
    normalised by sqrt((a + b^2)(1 - h)) have a mean square of 1. NaN with fewer than 3."""
    short = e_m < 0
    if short.sum() < 3:
        return float("nan")
    u2 = e_m[short] ** 2 / one_h[short]
    a = base_var[short]
    return max(_solve_b(lambda b: float(np.mean(u2 / (a + b * b + 1e-12))) - 1.0),
               MIN_SIGMA_M)


def los_side_b(e_m: np.ndarray, base_var: np.ndarray, one_h: np.ndarray) -> float:
    """Link sigma b [m] from the line-of-sight side: the short residuals (e < 0, which NLOS
    never produces) normalised by sqrt((a + b^2)(1 - h)) have a MAD-scale of 1. NaN with
    fewer than 3 short residuals."""
    short = e_m < 0
    if short.sum() < 3:
        return float("nan")
    u = np.abs(e_m[short]) / np.sqrt(one_h[short])
    a = base_var[short]
    return max(_solve_b(lambda b: MAD_TO_SIGMA * float(np.median(u / np.sqrt(a + b * b + 1e-12)))
                        - 1.0), MIN_SIGMA_M)


#: Long-side over short-side scale above which the residuals count as NLOS-skewed.
SKEW_RATIO = 1.5


def side_scales(e_m: np.ndarray, base_var: np.ndarray, one_h: np.ndarray) -> tuple[float, float]:
    """MAD-scale [m] of the short (e < 0) and of the long (e > 0) residuals, each normalised
    by sqrt(1 - h) and net of the row variance; NaN for a side with fewer than 3."""
    u = np.abs(e_m) / np.sqrt(one_h)
    out = []
    for side in (e_m < 0, e_m > 0):
        if side.sum() < 3:
            out.append(float("nan"))
            continue
        s2 = (MAD_TO_SIGMA * float(np.median(u[side]))) ** 2 - float(np.median(base_var[side]))
        out.append(float(np.sqrt(max(s2, MIN_SIGMA_M ** 2))))
    return out[0], out[1]


def nlos_skewed(e_m: np.ndarray, base_var: np.ndarray, one_h: np.ndarray) -> bool:
    """True when the long residuals are clearly wider than the short ones (ratio of their
    MAD-scales above :data:`SKEW_RATIO`): NLOS excess is in the set, the line-of-sight side is
    the honest test scale. A few gross outliers leave the medians, and so this, unmoved."""
    short, long_ = side_scales(e_m, base_var, one_h)
    return bool(np.isfinite(short) and np.isfinite(long_) and long_ > SKEW_RATIO * short)


def two_sided_b(e_m: np.ndarray, base_var: np.ndarray, one_h: np.ndarray) -> float:
    """Link sigma b [m] from all residuals normalised by sqrt((a + b^2)(1 - h)): their
    MAD-scale is 1 (robust to the few outliers of a mostly line-of-sight site)."""
    u = np.abs(e_m) / np.sqrt(one_h)
    return max(_solve_b(lambda b: MAD_TO_SIGMA * float(np.median(u / np.sqrt(base_var + b * b + 1e-12)))
                        - 1.0), MIN_SIGMA_M)
