"""Downlink TDoA: a listener's position from corrected arrival times (paper Section IV-B1).

After the AURA corrections (relative clock calibration and the responders' reply delays),
the listener has, for every talker i at a known position a_i, an arrival time
t_i = |x - a_i| / c + tau with one unknown offset tau (the listener's clock). With
rho_i = c t_i and b = c tau the model is rho_i = |x - a_i| + b: four unknowns, so at least
four talkers (five for any redundancy). Time differences against a reference talker are the
same data (the reference's time goes into b).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from app.core.topology import geometry as geo
from app.core.ranging.constants import SPEED_OF_LIGHT_AIR_M_S
from app.errors import InputError


@dataclass(frozen=True, eq=False)
class TdoaFix:
    """position_m (3,), offset_s (the listener's clock offset tau), covariance_m2 (3, 3) of the
    position, residuals_s (m,), chi2, success and message."""

    position_m: np.ndarray
    offset_s: float
    covariance_m2: np.ndarray
    residuals_s: np.ndarray
    chi2: float
    iterations: int
    success: bool
    message: str


def _gauss_newton(x, b, a, rho, cf, iters, side=None):
    """Gauss-Newton on (x, b); ``side`` (centre, down) keeps x on the down side."""
    ok = False
    it = 0
    for it in range(1, iters + 1):
        diff = x - a
        d = np.linalg.norm(diff, axis=1)
        e = rho - d - b
        jac = np.column_stack([diff / d[:, None], np.ones(d.size)])   # d model / d (x, b)
        wj = scipy.linalg.cho_solve(cf, jac)
        step = np.linalg.lstsq(jac.T @ wj, wj.T @ e, rcond=None)[0]
        x, b = x + step[:3], b + step[3]
        if side is not None:
            h = float((x - side[0]) @ side[1])
            if h < 0:
                x = x - h * side[1]
        if np.max(np.abs(step)) < 1e-10:
            ok = True
            break
    d = np.linalg.norm(x - a, axis=1)
    e = rho - d - b
    return x, b, float(e @ scipy.linalg.cho_solve(cf, e)), it, ok


def tdoa_localize(anchors_m, arrival_s, sigma_s: float,
                  speed_of_light_m_s: float = SPEED_OF_LIGHT_AIR_M_S,
                  anchor_cov_m2=None, down=None, max_iter: int = 50) -> TdoaFix:
    """Listener position from corrected arrival times with a common unknown offset.

    Parameters
    ----------
    anchors_m : (m, 3) talker positions [m]. arrival_s : (m,) corrected arrival times [s]
        (any common offset). sigma_s : timing sigma per arrival [s].
    anchor_cov_m2 : (3m, 3m) joint covariance of the talker positions, or None; with it the
        talkers' uncertainty is added to the timing noise along the lines of sight.
    down : (3,) of the two mirror solutions about the talkers' plane, prefer this side
        (default -z: listeners below ceiling anchors).
    """
    a = np.asarray(anchors_m, dtype=float).reshape(-1, 3)
    t = np.asarray(arrival_s, dtype=float).reshape(-1)
    m = a.shape[0]
    if t.size != m:
        raise InputError("one arrival time per talker is needed")
    if m < 4:
        raise InputError(f"{m} talkers: downlink TDoA needs at least 4")
    if not np.all(np.isfinite(t)) or not (math.isfinite(sigma_s) and sigma_s > 0):
        raise InputError("arrival times must be finite and sigma_s positive")
    c = float(speed_of_light_m_s)
    rho = c * (t - t.min())
    s2 = (c * sigma_s) ** 2
    ca = None if anchor_cov_m2 is None else np.asarray(anchor_cov_m2, dtype=float)
    dn = np.array([0.0, 0.0, -1.0]) if down is None else np.asarray(down, dtype=float)
    # Start: the range to the earliest talker is unknown; try 2 m and 10 m, multilaterate on
    # both sides of the talkers' plane, refine all four unknowns.
    centre = a.mean(axis=0)
    best: dict[bool, tuple] = {}
    for guess in (2.0, 10.0):
        b0 = -guess
        ranges = np.maximum(rho - b0, 0.05)
        for sign in (1.0, -1.0):
            x0 = geo.multilaterate(a[None], ranges[None], np.ones((1, m), dtype=bool),
                                   down=sign * dn)[0]
            keep = (centre, dn) if sign > 0 else None
            cf = _noise(a, x0, s2, ca)
            x, b, chi2, it, ok = _gauss_newton(x0, b0, a, rho, cf, max_iter, keep)
            cf = _noise(a, x, s2, ca)
            x, b, chi2, it2, ok = _gauss_newton(x, b, a, rho, cf, max_iter, keep)
            below = float((x - centre) @ dn) >= 0
            if below not in best or chi2 < best[below][3]:
                best[below] = (x, b, cf, chi2, it + it2, ok)
    # The vertical is weak in TDoA under ceiling anchors: the mirror image above them is
    # taken only when the data prefer it clearly (by more than 9 in chi2).
    pick = True if True in best else False
    if False in best and True in best and best[False][3] + 9.0 < best[True][3]:
        pick = False
    x, b, cf, chi2, it, ok = best[pick]
    it2 = 0
    diff = x - a
    d = np.linalg.norm(diff, axis=1)
    jac = np.column_stack([diff / d[:, None], np.ones(m)])
    info = jac.T @ scipy.linalg.cho_solve(cf, jac)
    cov = np.linalg.pinv(info)[:3, :3]
    e = rho - d - b
    return TdoaFix(position_m=x, offset_s=float(t.min() + b / c), covariance_m2=cov,
                   residuals_s=e / c, chi2=chi2, iterations=it + it2, success=bool(ok),
                   message="converged" if ok else "maximum number of iterations reached")


def _noise(a: np.ndarray, x: np.ndarray, s2: float, ca) -> tuple:
    m = a.shape[0]
    r = s2 * np.eye(m)
    if ca is not None:
        diff = x - a
        u = diff / np.linalg.norm(diff, axis=1)[:, None]
        blk = np.zeros((m, 3 * m))
        for i in range(m):
            blk[i, 3 * i:3 * i + 3] = -u[i]
        r = r + blk @ ca @ blk.T
    return scipy.linalg.cho_factor(r)
