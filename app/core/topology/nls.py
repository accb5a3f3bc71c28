"""Nonlinear least squares of topology discovery with geometric alignment (paper eq. 14-16).

Cost: sum over active pairs ((r_ij - |x_i - x_j| - b) / sigma_ij)^2 (eq. 14, with an optional
common range offset b) plus sum over surveyed coordinates ((x_kc - x_kc,meas) / sigma_GA)^2
(eq. 16, a partially surveyed device contributes only its measured coordinates).
Solved by Levenberg-Marquardt on the block normal equations of app.core.topology.covariance with the
analytic Jacobian; a robust pass uses iteratively reweighted soft-L1.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from app.core.topology import covariance as cov
from app.errors import CalibrationError

log = logging.getLogger(__name__)


@dataclass(eq=False)
class Model:
    """Observations and parameter layout.

    pair_p, pair_q : (P,) device indices of each pair observation.
    pair_r_m : (P,) range [m] (mean of the pair's rows). pair_sigma_m : (P,) its sigma [m].
    sv_dev, sv_coord : (S,) surveyed device index and coordinate (0 x, 1 y, 2 z).
    sv_value_m, sv_sigma_m : (S,) surveyed value and its sigma [m].
    free : (n, 3) bool, False for coordinates held fixed to remove the gauge freedom.
    eliminate : (n,) bool, devices eliminated first (tags without tag-tag ranges).
    offset : estimate one common range offset b [m].
    Observation index: pairs first (0 .. P-1), then survey rows.
    """

    n: int
    pair_p: np.ndarray
    pair_q: np.ndarray
    pair_r_m: np.ndarray
    pair_sigma_m: np.ndarray
    sv_dev: np.ndarray
    sv_coord: np.ndarray
    sv_value_m: np.ndarray
    sv_sigma_m: np.ndarray
    free: np.ndarray
    eliminate: np.ndarray
    offset: bool = False
    _lay: dict = field(default_factory=dict, repr=False)

    @property
    def n_pairs(self) -> int:
        return int(self.pair_p.size)

    @property
    def n_obs(self) -> int:
        return int(self.pair_p.size + self.sv_dev.size)

    def layout(self) -> dict:
        """Index maps (cached): K columns, E blocks and the padded E-link structure."""
        if self._lay:
            return self._lay
        n = self.n
        elim = np.asarray(self.eliminate, dtype=bool)
        eblk = np.full(n, -1, dtype=np.int64)
        eblk[elim] = np.arange(int(elim.sum()))
        kcol = np.full((n, 3), -1, dtype=np.int64)
        kmask = (~elim)[:, None] & np.asarray(self.free, dtype=bool)
        kcol[kmask] = np.arange(int(kmask.sum()))
        dk = int(kmask.sum())
        off = -1
        if self.offset:
            off, dk = dk, dk + 1
        p, q = self.pair_p, self.pair_q
        pe, qe = eblk[p] >= 0, eblk[q] >= 0
        if np.any(pe & qe):
            raise ValueError("a pair between two eliminated devices")
        ek = np.flatnonzero(pe | qe)
        blk = np.where(pe[ek], eblk[p[ek]], eblk[q[ek]])
        order = np.argsort(blk, kind="stable")
        ek, blk = ek[order], blk[order]
        ne = int(elim.sum())
        counts = np.bincount(blk, minlength=ne) if ne else np.zeros(0, dtype=np.int64)
        width = max(int(counts.max()) if counts.size else 0, 1)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]]) if ne else np.zeros(0, dtype=np.int64)
        slot = np.arange(ek.size) - (starts[blk] if ek.size else 0)
        ek_obs = np.full((ne, width), -1, dtype=np.int64)
        ek_obs[blk, slot] = ek
        self._lay = dict(eblk=eblk, kcol=kcol, dk=dk, off=off, ne=ne, ek=ek, ek_blk=blk,
                         ek_slot=slot, ek_obs=ek_obs, ek_p_is_e=pe[ek],
                         kk=np.flatnonzero(~(pe | qe)))
        return self._lay


def _index_cache(model: Model) -> dict:
    """Index arrays of the linearisation that do not change with the estimate (cached)."""
    lay = model.layout()
    if "lin_idx" in lay:
        return lay["lin_idx"]
    p, q = model.pair_p, model.pair_q
    kcol, eblk, off, ne = lay["kcol"], lay["eblk"], lay["off"], lay["ne"]
    q_w = 4 if off >= 0 else 3
    ek, blk, slot = lay["ek"], lay["ek_blk"], lay["ek_slot"]
    width = lay["ek_obs"].shape[1]
    ek_ki = np.full((ne, width, q_w), -1, dtype=np.int64)
    pis = lay["ek_p_is_e"]
    other = np.where(pis, q[ek], p[ek]) if ek.size else np.zeros(0, dtype=np.int64)
    if ek.size:
        ek_ki[blk, slot, :3] = kcol[other]
        if off >= 0:
            ek_ki[blk, slot, 3] = off
    kk = lay["kk"]
    npair = p.size
    sv_k = np.flatnonzero(eblk[model.sv_dev] < 0)
    sv_e = np.flatnonzero(eblk[model.sv_dev] >= 0)
    kk_obs = np.concatenate([kk, npair + sv_k])
    kk_ki = np.full((kk_obs.size, 7), -1, dtype=np.int64)
    nk = kk.size
    if nk:
        kk_ki[:nk, :3] = kcol[p[kk]]
        kk_ki[:nk, 3:6] = kcol[q[kk]]
        if off >= 0:
            kk_ki[:nk, 6] = off
    if sv_k.size:
        kk_ki[nk:, 0] = kcol[model.sv_dev[sv_k], model.sv_coord[sv_k]]
    cache = dict(ek_ki=ek_ki, ek_keep=(ek_ki[blk, slot] >= 0) if ek.size else None,
                 kk_obs=kk_obs, kk_ki=kk_ki, kk_keep=kk_ki[:nk] >= 0, sv_k=sv_k, sv_e=sv_e,
                 sv_k_ok=kk_ki[nk:, 0] >= 0, se_obs=npair + sv_e,
                 se_blk=eblk[model.sv_dev[sv_e]], se_coord=model.sv_coord[sv_e], q_w=q_w)
    lay["lin_idx"] = cache
    return cache


def linearise(model: Model, x: np.ndarray, b: float = 0.0) -> cov.Linearised:
    """Whitened residuals and analytic Jacobian rows at positions ``x`` (n, 3), offset ``b``."""
    lay = model.layout()
    c = _index_cache(model)
    p, q = model.pair_p, model.pair_q
    sig = model.pair_sigma_m
    diff = x[p] - x[q]
    d = np.sqrt(np.einsum("ij,ij->i", diff, diff))
    jq = diff / (np.maximum(d, 1e-12) * sig)[:, None]      # d s / d x_q;  d s / d x_p = -jq
    s_pair = (model.pair_r_m - d - b) / sig
    s_sv = (x[model.sv_dev, model.sv_coord] - model.sv_value_m) / model.sv_sigma_m
    s = np.concatenate([s_pair, s_sv])
    off, dk, ne = lay["off"], lay["dk"], lay["ne"]
    ek, blk, slot = lay["ek"], lay["ek_blk"], lay["ek_slot"]
    width = lay["ek_obs"].shape[1]
    q_w = c["q_w"]
    ek_a = np.zeros((ne, width, 3))
    ek_kv = np.zeros((ne, width, q_w))
    if ek.size:
        sign = np.where(lay["ek_p_is_e"], -1.0, 1.0)[:, None]
        j = jq[ek]
        ek_a[blk, slot] = sign * j
        kv = np.zeros((ek.size, q_w))
        kv[:, :3] = -sign * j
        if off >= 0:
            kv[:, 3] = -1.0 / sig[ek]
        ek_kv[blk, slot] = kv * c["ek_keep"]
    kk = lay["kk"]
    nk = kk.size
    kk_kv = np.zeros((c["kk_obs"].size, 7))
    if nk:
        j = jq[kk]
        kk_kv[:nk, :3] = -j
        kk_kv[:nk, 3:6] = j
        if off >= 0:
            kk_kv[:nk, 6] = -1.0 / sig[kk]
        kk_kv[:nk] *= c["kk_keep"]
    if c["sv_k"].size:
        kk_kv[nk:, 0] = c["sv_k_ok"] / model.sv_sigma_m[c["sv_k"]]
    return cov.Linearised(
        s=s, ne=ne, dk=dk, ek_obs=lay["ek_obs"], ek_a=ek_a, ek_ki=c["ek_ki"], ek_kv=ek_kv,
        kk_obs=c["kk_obs"], kk_ki=c["kk_ki"], kk_kv=kk_kv, se_obs=c["se_obs"],
        se_blk=c["se_blk"], se_coord=c["se_coord"], se_val=1.0 / model.sv_sigma_m[c["sv_e"]],
    )


@dataclass(frozen=True, eq=False)
class Fit:
    """Result of :func:`solve`: positions (n, 3) [m], offset [m], whitened residuals (n_obs,),
    cost (sum of rho over active observations), iterations, convergence flag and message."""

    x: np.ndarray
    offset_m: float
    s: np.ndarray
    cost: float
    iterations: int
    converged: bool
    message: str
    last_neq: cov.NormalEquations | None = None   # normal equations of the last step
    last_damping: float = 0.0


def _rho(s: np.ndarray, loss: str, f: float, plain: np.ndarray | None = None) -> np.ndarray:
    """Loss of whitened residuals ``s``; where ``plain`` is True the loss is quadratic."""
    s2 = s * s
    if loss == "soft_l1":
        r = 2 * f * f * (np.sqrt(1 + s2 / (f * f)) - 1)
    elif loss == "cauchy":
        r = f * f * np.log1p(s2 / (f * f))
    else:
        return s2
    return r if plain is None else np.where(plain, s2, r)


def _irls_weight(s: np.ndarray, loss: str, f: float, plain: np.ndarray | None = None) -> np.ndarray:
    s2 = s * s
    if loss == "soft_l1":
        w = 1.0 / np.sqrt(1 + s2 / (f * f))
    elif loss == "cauchy":
        w = 1.0 / (1 + s2 / (f * f))
    else:
        return np.ones_like(s2)
    return w if plain is None else np.where(plain, 1.0, w)


def robust_cost(model: Model, x: np.ndarray, b: float, f_scale: float,
                active: np.ndarray | None = None) -> float:
    """Soft-L1 cost of all (or the ``active``) observations at ``x``, ``b``."""
    s = linearise(model, x, b).s
    if active is not None:
        s = s[active]
    return float(_rho(s, "soft_l1", f_scale).sum())


def _apply(model: Model, x: np.ndarray, b: float, d_k: np.ndarray, d_e: np.ndarray,
           z_max: np.ndarray | None) -> tuple[np.ndarray, float]:
    lay = model.layout()
    xn = x.copy()
    kcol = lay["kcol"]
    m = kcol >= 0
    xn[m] += d_k[kcol[m]]
    elim = lay["eblk"] >= 0
    xn[elim] += d_e[lay["eblk"][elim]]
    bn = b + (float(d_k[lay["off"]]) if lay["off"] >= 0 else 0.0)
    if z_max is not None:
        lim = np.isfinite(z_max)
        xn[lim, 2] = np.minimum(xn[lim, 2], z_max[lim])
    return xn, bn


def solve(model: Model, x0: np.ndarray, b0: float = 0.0, active: np.ndarray | None = None,
          loss: str = "linear", f_scale: float = 2.0, z_max: np.ndarray | None = None,
          max_iter: int = 100, ftol: float = 1e-10, xtol_m: float = 1e-6,
          nlos: bool = False, should_stop: Callable[[], bool] | None = None) -> Fit:
    """Minimise the eq. 16 cost from ``x0`` by Levenberg-Marquardt.

    ``active`` (n_obs,) bool selects the observations; ``loss`` is ``"linear"``,
    ``"soft_l1"`` or ``"cauchy"`` (whitened residuals, scale ``f_scale``); ``z_max`` (n,) keeps devices below
    a height (NaN: no bound). With ``nlos`` the robust loss applies only to ranges longer
    than the model (NLOS excess path is never negative); shorter ones stay quadratic, so a
    tag cannot drift to lengthen all its ranges. Non-convergence is reported, not raised.
    """
    act = np.ones(model.n_obs, dtype=bool) if active is None else np.asarray(active, dtype=bool)
    x = np.asarray(x0, dtype=float).copy()
    if z_max is not None:
        lim = np.isfinite(z_max)
        x[lim, 2] = np.minimum(x[lim, 2], z_max[lim])
    b = float(b0)
    lin = linearise(model, x, b)
    npair = model.n_pairs

    def plain_of(sv: np.ndarray) -> np.ndarray | None:
        if not nlos:
            return None
        m = np.zeros(sv.size, dtype=bool)
        m[:npair] = sv[:npair] <= 0
        return m

    def total(sv: np.ndarray) -> float:
        return float(_rho(sv, loss, f_scale, plain_of(sv))[act].sum())

    cost = total(lin.s)
    lam = 1e-6
    last_neq, last_lam = None, 0.0
    converged, message, it = False, "maximum number of iterations reached", 0
    for it in range(1, max_iter + 1):
        if should_stop is not None and should_stop():
            message = "stopped"
            break
        w = np.where(act, _irls_weight(lin.s, loss, f_scale, plain_of(lin.s)), 0.0)
        neq = cov.build(lin, w)
        accepted = False
        for _ in range(12):
            try:
                d_k, d_e = cov.solve_step(neq, lam)
            except CalibrationError:
                lam *= 10
                continue
            # Along weak directions (heights under a ceiling) the Gauss-Newton model misjudges
            # the curvature and overshoots: shorten the step before raising the damping.
            for frac in (1.0, 0.5, 0.25):
                xn, bn = _apply(model, x, b, frac * d_k, frac * d_e, z_max)
                ln = linearise(model, xn, bn)
                cn = total(ln.s)
                if np.isfinite(cn) and cn <= cost:
                    accepted = True
                    break
            if accepted:
                break
            lam *= 6
        if not accepted:
            converged, message = True, "no further decrease of the cost"
            break
        last_neq, last_lam = neq, lam
        step = float(np.max(np.abs(xn - x))) if x.size else 0.0
        step = max(step, abs(bn - b))
        decrease = cost - cn
        x, b, lin, cost = xn, bn, ln, cn
        lam = max(lam / 10, 1e-12)
        # a chi2 change of 1e-6 moves the estimate by 0.1 % of its sigma along the weakest
        # direction: flat valleys (tags in the anchor plane) stop there
        if step < xtol_m or decrease <= max(ftol * cost, 1e-6):
            converged, message = True, "converged"
            break
    return Fit(x=x, offset_m=b, s=lin.s, cost=cost, iterations=it, converged=converged,
               message=message, last_neq=last_neq, last_damping=last_lam)
