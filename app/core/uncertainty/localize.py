"""Tag localization with the anchors' uncertainty (paper eq. 17) and a fast fixed-anchor path.

Eq. 17 estimates the tag t together with updated anchors a' from the ranges r_i to the
visible anchors and the prior a^ ~ N(a, Ca):

    sum_i ((r_i - |a'_i - t|) / s)^2 + (a' - a^)' Ca^-1 (a' - a^).

Anchors the tag does not see enter only through the prior, so they are integrated out
exactly by keeping the visible block of Ca; their update follows from the conditional mean.
The fast path keeps the anchors at a^ and weights the ranges with R = s^2 I + Ja Ca Ja'
(the anchors' uncertainty along the lines of sight): to first order the same tag estimate
and exactly the eq. 18 covariance, with 3 unknowns instead of 3 + 3m.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from app.core.topology import geometry as geo
from app.errors import InputError

#: Added to the anchors' prior covariance so anchors held fixed (zero variance) stay fixed.
_JITTER_M2 = 1e-12


@dataclass(frozen=True, eq=False)
class TagFix:
    """A tag position: position_m (3,), covariance_m2 (3, 3), residuals_m (m,) of the ranges
    used, anchors_m (n, 3) the anchors as updated by eq. 17 (the input ones on the fast path),
    chi2 of the fit, success and message."""

    position_m: np.ndarray
    covariance_m2: np.ndarray
    residuals_m: np.ndarray
    anchors_m: np.ndarray
    chi2: float
    iterations: int
    success: bool
    message: str


def _check(anchor_index, ranges_m, anchors_m, anchor_cov_m2, sigma_uwb_m):
    a = np.asarray(anchors_m, dtype=float).reshape(-1, 3)
    n = a.shape[0]
    idx = np.asarray(anchor_index, dtype=np.int64).reshape(-1)
    r = np.asarray(ranges_m, dtype=float).reshape(-1)
    if idx.size != r.size:
        raise InputError("one anchor index per range is needed")
    if idx.size < 3:
        raise InputError(f"{idx.size} ranges: a tag needs ranges to at least 3 anchors")
    if np.any((idx < 0) | (idx >= n)):
        raise InputError("anchor index out of range")
    if np.unique(idx).size != idx.size:
        raise InputError("each anchor may appear once (average repeated ranges first)")
    if not np.all(np.isfinite(r)) or np.any(r <= 0):
        raise InputError("ranges must be positive finite distances in metres")
    if not (math.isfinite(sigma_uwb_m) and sigma_uwb_m > 0):
        raise InputError(f"sigma_UWB must be a positive distance, not {sigma_uwb_m}")
    c = np.zeros((3 * n, 3 * n)) if anchor_cov_m2 is None else np.asarray(anchor_cov_m2, dtype=float)
    if c.shape != (3 * n, 3 * n):
        raise InputError(f"anchor covariance must be {3 * n} x {3 * n}")
    return a, idx, r, c


def _start(a_vis: np.ndarray, r: np.ndarray, down) -> np.ndarray:
    return geo.multilaterate(a_vis[None], r[None], np.ones((1, r.size), dtype=bool),
                             down=down)[0]


def _block_rows(idx: np.ndarray) -> np.ndarray:
    return (3 * idx[:, None] + np.arange(3)).reshape(-1)


def localize_tag(anchor_index, ranges_m, anchors_m, anchor_cov_m2, sigma_uwb_m: float,
                 method: str = "full", start_m=None, down=None, max_iter: int = 50) -> TagFix:
    """Position of one tag from ranges to known anchors.

    Parameters
    ----------
    anchor_index : (m,) index into ``anchors_m`` of the anchor of each range.
    ranges_m : (m,) ranges [m] (one per anchor). anchors_m : (n, 3) [m].
    anchor_cov_m2 : (3n, 3n) joint covariance of the anchors, or None (exactly known).
    sigma_uwb_m : range sigma [m]. method : ``"full"`` (eq. 17, anchors updated) or
        ``"fast"`` (anchors fixed, their uncertainty as correlated range noise).
    start_m : (3,) start; default multilateration, on the ``down`` side (default -z) of the
        anchors' plane.
    """
    a, idx, r, c = _check(anchor_index, ranges_m, anchors_m, anchor_cov_m2, sigma_uwb_m)
    if method not in ("full", "fast"):
        raise InputError(f"method must be 'full' or 'fast', not {method!r}")
    a_vis = a[idx]
    t = _start(a_vis, r, down) if start_m is None else np.asarray(start_m, dtype=float).copy()
    rows = _block_rows(idx)
    c_vv = c[np.ix_(rows, rows)] + _JITTER_M2 * np.eye(rows.size)
    s2 = sigma_uwb_m**2
    if method == "fast":
        return _fast(a, idx, r, c_vv, s2, t, max_iter)
    return _full(a, idx, r, c, c_vv, rows, s2, t, max_iter)


def _fast(a, idx, r, c_vv, s2, t, max_iter) -> TagFix:
    m = idx.size
    a_vis = a[idx]
    it = 0
    msg = "maximum number of iterations reached"
    ok = False
    for it in range(1, max_iter + 1):
        diff = t - a_vis
        d = np.linalg.norm(diff, axis=1)
        u = diff / d[:, None]
        blk = np.zeros((m, 3 * m))
        for i in range(m):
            blk[i, 3 * i:3 * i + 3] = -u[i]
        cov_r = s2 * np.eye(m) + blk @ c_vv @ blk.T
        cf = scipy.linalg.cho_factor(cov_r)
        e = r - d
        wu = scipy.linalg.cho_solve(cf, u)
        info = u.T @ wu
        step = np.linalg.solve(info, wu.T @ e)
        t = t + step
        if np.max(np.abs(step)) < 1e-9:
            ok, msg = True, "converged"
            break
    diff = t - a_vis
    d = np.linalg.norm(diff, axis=1)
    e = r - d
    u = diff / d[:, None]
    blk = np.zeros((m, 3 * m))
    for i in range(m):
        blk[i, 3 * i:3 * i + 3] = -u[i]
    cf = scipy.linalg.cho_factor(s2 * np.eye(m) + blk @ c_vv @ blk.T)
    info = u.T @ scipy.linalg.cho_solve(cf, u)
    chi2 = float(e @ scipy.linalg.cho_solve(cf, e))
    return TagFix(position_m=t, covariance_m2=np.linalg.inv(info), residuals_m=e,
                  anchors_m=a.copy(), chi2=chi2, iterations=it, success=ok, message=msg)


def _full(a, idx, r, c, c_vv, rows, s2, t, max_iter) -> TagFix:
    """Gauss-Newton on (t, a'_visible) with the whitened prior L^-1 (a' - a^), Ca = L L'."""
    m = idx.size
    low = np.linalg.cholesky(c_vv)
    a0 = a[idx].reshape(-1)
    av = a0.copy()
    sig = math.sqrt(s2)
    it = 0
    ok, msg = False, "maximum number of iterations reached"

    def system(t, av):
        ap = av.reshape(m, 3)
        diff = t - ap
        d = np.linalg.norm(diff, axis=1)
        u = diff / d[:, None]
        res = np.concatenate([(r - d) / sig, scipy.linalg.solve_triangular(low, av - a0, lower=True)])
        jac = np.zeros((4 * m, 3 + 3 * m))
        jac[:m, :3] = -u / sig
        for i in range(m):
            jac[i, 3 + 3 * i:6 + 3 * i] = u[i] / sig
        jac[m:, 3:] = scipy.linalg.solve_triangular(low, np.eye(3 * m), lower=True)
        return res, jac

    for it in range(1, max_iter + 1):
        res, jac = system(t, av)
        step = np.linalg.lstsq(jac, -res, rcond=None)[0]
        t = t + step[:3]
        av = av + step[3:]
        if np.max(np.abs(step)) < 1e-9:
            ok, msg = True, "converged"
            break
    res, jac = system(t, av)
    cov_all = np.linalg.inv(jac.T @ jac)
    # anchors the tag does not see follow the visible ones through the prior
    upd = a.reshape(-1).copy()
    upd[rows] = av
    others = np.setdiff1d(np.arange(3 * a.shape[0]), rows)
    if others.size:
        gain = c[np.ix_(others, rows)] @ np.linalg.inv(c_vv)
        upd[others] = a.reshape(-1)[others] + gain @ (av - a0)
    d = np.linalg.norm(t - av.reshape(m, 3), axis=1)
    return TagFix(position_m=t, covariance_m2=cov_all[:3, :3], residuals_m=r - d,
                  anchors_m=upd.reshape(-1, 3), chi2=float(res @ res), iterations=it,
                  success=ok, message=msg)
