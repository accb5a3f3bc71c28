"""Normal equations of the topology least squares in block form, solved by eliminating tags.

Unknowns split into a kept set K (anchors, tags that range to other tags, the optional range
offset; gauge-fixed coordinates removed) and an eliminated set E of devices whose 3 x 3 block
couples only to K (tag stops). With N the Gauss-Newton Hessian J' W J (paper Section III-B:
the Laplace covariance is its inverse), the Schur complement

    S = N_KK - N_KE N_EE^-1 N_EK

gives Cov_KK = S^-1 and, per tag t with M_t = N_tt^-1 and links l (rows a_l on t, k_l on K),

    Cov_tt = M_t + Q_t G_t Q_t',   Q_t = M_t A_t' W_t,   G_t[l, m] = k_l' Cov_KK k_m,

so marginals and leverages h = j' N^-1 j never need the dense (3n x 3n) matrix.
Rows are whitened (divided by their sigma).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from app.core.topology.schur_groups import schur_term
from app.errors import CalibrationError

#: Largest gathered block per chunk (floats) when forming G_t for many tags.
_CHUNK_FLOATS = 2_000_000
#: Above this many scattered entries the Schur complement is formed by groups of tags.
_SPARSE_ABOVE = 200_000
_UNDETERMINED = ("the ranges do not determine every coordinate (too few ranges, a flexible "
                 "ranging graph, or anchors all at one height with no tag stops below them): "
                 "add tag stops or ranges, or survey the heights")
#: Up to this many unknowns the normal equations are one dense matrix.
_DENSE_UP_TO = 150


@dataclass(eq=False)
class Linearised:
    """Whitened residuals and Jacobian rows of every observation at one estimate.

    ``ek_*``: pair observations with one end in E, padded per E block:
    ``ek_obs`` (ne, L) observation index or -1, ``ek_a`` (ne, L, 3) d s / d x_t,
    ``ek_ki`` / ``ek_kv`` (ne, L, q) K columns (-1: none) and values.
    ``kk_obs`` (Q,), ``kk_ki`` / ``kk_kv`` (Q, 7): observations entirely in K (pairs between
    kept devices and survey coordinates of kept devices). ``se_obs``, ``se_blk``, ``se_coord``,
    ``se_val``: survey coordinates of E devices. ``s`` (n_obs,) whitened residuals.
    """

    s: np.ndarray
    ne: int
    dk: int
    ek_obs: np.ndarray
    ek_a: np.ndarray
    ek_ki: np.ndarray
    ek_kv: np.ndarray
    kk_obs: np.ndarray
    kk_ki: np.ndarray
    kk_kv: np.ndarray
    se_obs: np.ndarray
    se_blk: np.ndarray
    se_coord: np.ndarray
    se_val: np.ndarray


@dataclass(eq=False)
class NormalEquations:
    """N = J' W J and g = J' W s in block form (see module docstring); N_KE is never formed,
    its products are scattered from the link rows."""

    lin: Linearised
    weight: np.ndarray          # (n_obs,) weights, 0 for inactive observations
    link_w: np.ndarray          # (ne, L) weight of each E link (0 for padding)
    n_ee: np.ndarray            # (ne, 3, 3)
    g_e: np.ndarray             # (ne, 3)
    n_kk: np.ndarray            # (dk, dk)
    g_k: np.ndarray             # (dk,)
    dense: tuple | None = None  # small problems: (J (n_obs, p), N (p, p), g (p,)), K then E
    cache: dict | None = None   # damping -> factorisation, reused by covariance()


def _pad_index(ki: np.ndarray, dk: int) -> np.ndarray:
    """K column indices with -1 sent to a trash column ``dk``."""
    return np.where(ki >= 0, ki, dk)


def _scatter_outer(acc: np.ndarray, ki: np.ndarray, kv: np.ndarray, dk: int) -> None:
    """acc[(dk+1)^2] += sum over rows of kv kv' at (ki, ki) (rows (r, q))."""
    idx = ki[:, :, None] * (dk + 1) + ki[:, None, :]
    acc += np.bincount(idx.ravel(), (kv[:, :, None] * kv[:, None, :]).ravel(),
                       minlength=(dk + 1) ** 2)


def _dense_jacobian(lin: Linearised) -> np.ndarray:
    """The whitened Jacobian (n_obs, dk + 3 ne), K columns first, for small problems."""
    dk, ne = lin.dk, lin.ne
    p = dk + 3 * ne
    jac = np.zeros((lin.s.size, p + 1))                    # last column: trash for -1
    ok = lin.ek_obs >= 0
    rows = lin.ek_obs[ok]
    blk = np.broadcast_to(np.arange(ne)[:, None], lin.ek_obs.shape)[ok]
    jac[rows[:, None], dk + 3 * blk[:, None] + np.arange(3)] = lin.ek_a[ok]
    kcols = np.where(lin.ek_ki[ok] >= 0, lin.ek_ki[ok], p)
    jac[rows[:, None], kcols] += lin.ek_kv[ok]
    if lin.kk_obs.size:
        kcols = np.where(lin.kk_ki >= 0, lin.kk_ki, p)
        np.add.at(jac, (np.repeat(lin.kk_obs, kcols.shape[1]), kcols.ravel()), lin.kk_kv.ravel())
    if lin.se_obs.size:
        jac[lin.se_obs, dk + 3 * lin.se_blk + lin.se_coord] = lin.se_val
    return jac[:, :p]


def build(lin: Linearised, weight: np.ndarray) -> NormalEquations:
    """Assemble the block normal equations with observation weights (robust or 0/1)."""
    w = np.asarray(weight, dtype=float)
    s = lin.s
    ne, dk = lin.ne, lin.dk
    if dk + 3 * ne <= _DENSE_UP_TO:
        # a few dozen unknowns: one dense matrix is cheaper than the block bookkeeping
        jac = _dense_jacobian(lin)
        wj = jac * w[:, None]
        empty = np.zeros((0,))
        return NormalEquations(lin=lin, weight=w, link_w=empty, n_ee=empty, g_e=empty,
                               n_kk=empty, g_k=empty, dense=(jac, jac.T @ wj, wj.T @ s))
    ow = np.where(lin.ek_obs >= 0, w[np.maximum(lin.ek_obs, 0)], 0.0)      # (ne, L)
    osv = np.where(lin.ek_obs >= 0, s[np.maximum(lin.ek_obs, 0)], 0.0)
    wa = lin.ek_a * ow[:, :, None]
    n_ee = np.einsum("tli,tlj->tij", wa, lin.ek_a)
    g_e = np.einsum("tli,tl->ti", wa, osv)
    if lin.se_obs.size:
        sw = w[lin.se_obs] * lin.se_val**2
        np.add.at(n_ee, (lin.se_blk, lin.se_coord, lin.se_coord), sw)
        np.add.at(g_e, (lin.se_blk, lin.se_coord), w[lin.se_obs] * lin.se_val * s[lin.se_obs])
    acc = np.zeros((dk + 1) ** 2)
    g_k = np.zeros(dk + 1)
    q = lin.ek_ki.shape[2]
    if ne and dk:
        ki = _pad_index(lin.ek_ki, dk).reshape(-1, q)
        kv = (lin.ek_kv * np.sqrt(ow)[:, :, None]).reshape(-1, q)
        _scatter_outer(acc, ki, kv, dk)
        g_k += np.bincount(ki.ravel(), (lin.ek_kv * (ow * osv)[:, :, None]).ravel(),
                           minlength=dk + 1)
    if lin.kk_obs.size and dk:
        kw = w[lin.kk_obs]
        ki = _pad_index(lin.kk_ki, dk)
        _scatter_outer(acc, ki, lin.kk_kv * np.sqrt(kw)[:, None], dk)
        g_k += np.bincount(ki.ravel(), (lin.kk_kv * (kw * s[lin.kk_obs])[:, None]).ravel(),
                           minlength=dk + 1)
    n_kk = acc.reshape(dk + 1, dk + 1)[:dk, :dk].copy()
    return NormalEquations(lin=lin, weight=w, link_w=ow, n_ee=n_ee, g_e=g_e, n_kk=n_kk,
                           g_k=g_k[:dk].copy())


def _block_inverse(blocks: np.ndarray) -> np.ndarray:
    """Inverse of (ne, 3, 3) symmetric positive definite blocks; raises if one is singular."""
    if blocks.shape[0] == 0:
        return blocks.copy()
    try:
        chol = np.linalg.cholesky(blocks)
    except np.linalg.LinAlgError:
        raise CalibrationError("a tag stop's position is not determined by its ranges") from None
    inv_l = np.linalg.inv(chol)
    return np.einsum("tki,tkj->tij", inv_l, inv_l)


def _schur(neq: NormalEquations, damping: float) -> tuple[np.ndarray, np.ndarray, tuple]:
    """Damped blocks, M = N_EE^-1 and the Cholesky factor of the Schur complement
    S = N_KK - sum_t N_Kt M_t N_tK, scattered per tag from its links (chunked)."""
    if neq.cache is not None and damping in neq.cache:
        return neq.cache[damping]
    out = _schur_compute(neq, damping)
    if neq.cache is None:
        neq.cache = {}
    neq.cache[damping] = out
    return out


def _schur_compute(neq: NormalEquations, damping: float) -> tuple[np.ndarray, np.ndarray, tuple]:
    lin = neq.lin
    n_ee = neq.n_ee
    s = neq.n_kk.copy()                  # S, formed in place (its own copy)
    if damping:
        d_e = np.einsum("tii->ti", n_ee)
        floor_e = 1e-9 * max(float(d_e.mean()) if d_e.size else 1.0, 1e-12)
        n_ee = n_ee + damping * np.einsum("ti,ij->tij", np.maximum(d_e, floor_e), np.eye(3))
        d_k = np.diag(s)
        floor_k = 1e-9 * max(float(d_k.mean()) if d_k.size else 1.0, 1e-12)
        s[np.diag_indices_from(s)] += damping * np.maximum(d_k, floor_k)
    m = _block_inverse(n_ee)
    dk = lin.dk
    ne, big_l, q = lin.ek_ki.shape
    if dk == 0:
        return m, s, (np.zeros((0, 0)), False)
    if ne and ne * (big_l * q) ** 2 > _SPARSE_ABOVE:
        s -= schur_term(lin, neq.link_w, m)
    elif ne:
        wa = lin.ek_a * neq.link_w[:, :, None]
        ki = _pad_index(lin.ek_ki, dk)
        kv = lin.ek_kv
        acc = np.zeros((dk + 1) ** 2)
        per = max(1, _CHUNK_FLOATS // max(1, (big_l * q) ** 2))
        for a in range(0, ne, per):
            b = min(ne, a + per)
            c = np.einsum("tli,tij,tmj->tlm", wa[a:b], m[a:b], wa[a:b])
            vals = c[:, :, None, :, None] * kv[a:b, :, :, None, None] * kv[a:b, None, None, :, :]
            idx = ki[a:b, :, :, None, None] * (dk + 1) + ki[a:b, None, None, :, :]
            acc += np.bincount(idx.ravel(), vals.ravel(), minlength=(dk + 1) ** 2)
        s -= acc.reshape(dk + 1, dk + 1)[:dk, :dk]
    try:
        # the upper triangle only is read (S is symmetric up to rounding): no symmetrised copy
        factor = scipy.linalg.cho_factor(s, lower=False, check_finite=False)
    except np.linalg.LinAlgError:
        raise CalibrationError(_UNDETERMINED) from None
    if not np.all(np.isfinite(np.diag(factor[0]))) or np.any(np.diag(factor[0]) <= 0):
        raise CalibrationError(_UNDETERMINED)
    return m, s, factor


def _dense_factor(neq: NormalEquations, damping: float) -> tuple:
    _, n, _ = neq.dense
    if damping:
        d = np.diag(n)
        n = n + damping * np.diag(np.maximum(d, 1e-9 * max(float(d.mean()), 1e-12)))
    try:
        factor = scipy.linalg.cho_factor(n, lower=False, check_finite=False)
    except np.linalg.LinAlgError:
        raise CalibrationError(_UNDETERMINED) from None
    if not np.all(np.isfinite(factor[0])) or np.any(np.diag(factor[0]) <= 0):
        raise CalibrationError(_UNDETERMINED)
    return factor


def solve_step(neq: NormalEquations, damping: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Newton / Levenberg-Marquardt step (delta_K (dk,), delta_E (ne, 3)) for N d = -g."""
    lin = neq.lin
    if neq.dense is not None:
        d = -scipy.linalg.cho_solve(_dense_factor(neq, damping), neq.dense[2],
                                    check_finite=False)
        return d[:lin.dk], d[lin.dk:].reshape(-1, 3)
    m, _, factor = _schur(neq, damping)
    dk = lin.dk
    me_g = np.einsum("tij,tj->ti", m, neq.g_e)
    ki = _pad_index(lin.ek_ki, dk)
    d_k = np.zeros(0)
    if dk:
        # N_KE M g_E: each link adds w (a_l . M_t g_t) k_l
        coef = neq.link_w * np.einsum("tli,ti->tl", lin.ek_a, me_g)
        bmg = np.bincount(ki.ravel(), (lin.ek_kv * coef[:, :, None]).ravel(), minlength=dk + 1)
        d_k = -scipy.linalg.cho_solve(factor, neq.g_k - bmg[:dk], check_finite=False)
    dpad = np.r_[d_k, 0.0]
    kd = np.einsum("tlq,tlq->tl", lin.ek_kv, dpad[ki])                    # k_l' d_K
    coupling = np.einsum("tli,tl->ti", lin.ek_a, neq.link_w * kd)          # N_EK d_K
    d_e = -np.einsum("tij,tj->ti", m, neq.g_e + coupling)
    return d_k, d_e


@dataclass(eq=False)
class Covariance:
    """Inverse of N in the pieces the product needs.

    ``cov_kk`` (dk, dk): joint covariance of the kept parameters; ``cov_e`` (ne, 3, 3): tag
    marginals; ``leverage`` (n_obs,): h = j' N^-1 j for every observation (for inactive ones
    the same quadratic form, so the predicted residual variance is 1 + h).
    Units: whitened (multiply by nothing: rows were divided by their sigma).
    """

    cov_kk: np.ndarray
    cov_e: np.ndarray
    leverage: np.ndarray


def _gather_g(cov_pad: np.ndarray, ki: np.ndarray, kv: np.ndarray) -> np.ndarray:
    """G[t, l, m] = k_l' C k_m for padded sparse rows (ne, L, q)."""
    ne, big_l, q = ki.shape
    out = np.zeros((ne, big_l, big_l))
    per = max(1, _CHUNK_FLOATS // max(1, (big_l * q) ** 2))
    for a in range(0, ne, per):
        b = min(ne, a + per)
        idx = ki[a:b]
        blk = cov_pad[idx[:, :, :, None, None], idx[:, None, None, :, :]]  # (c, L, q, L, q)
        out[a:b] = np.einsum("tla,tlamb,tmb->tlm", kv[a:b], blk, kv[a:b], optimize=True)
    return out


def _factor_inverse(upper: np.ndarray) -> np.ndarray:
    """S^-1 from the upper Cholesky factor of S (LAPACK potri: a third of the work of
    solving for an identity), symmetric."""
    inv, info = scipy.linalg.lapack.dpotri(upper, lower=0)
    if info != 0:
        raise CalibrationError(_UNDETERMINED)
    return np.triu(inv) + np.triu(inv, 1).T


def covariance(neq: NormalEquations, damping: float = 0.0) -> Covariance:
    """Laplace covariance pieces and leverages at the estimate of ``neq``; ``damping`` other
    than 0 reuses the (nearly undamped) factorisation of a last Levenberg-Marquardt step."""
    lin = neq.lin
    if neq.dense is not None:
        jac = neq.dense[0]
        p = jac.shape[1]
        _dense_factor(neq, 0.0)                  # raises a clear error if N is singular
        # inv, not cho_solve with an identity: multi-threaded triangular solves with many
        # right-hand sides cost more than they save at this size
        full = np.linalg.inv(neq.dense[1])
        full = (full + full.T) / 2
        dk = lin.dk
        e = full[dk:, dk:].reshape(lin.ne, 3, lin.ne, 3)
        cov_e = np.einsum("tatb->tab", e) if lin.ne else np.zeros((0, 3, 3))
        lev = np.einsum("ij,ij->i", jac @ full, jac)
        return Covariance(cov_kk=full[:dk, :dk], cov_e=cov_e, leverage=lev)
    m, _, factor = _schur(neq, damping)
    dk = lin.dk
    cov_kk = _factor_inverse(factor[0]) if dk else np.zeros((0, 0))
    pad = np.zeros((dk + 1, dk + 1))
    pad[:dk, :dk] = cov_kk
    n_obs = lin.s.size
    lev = np.zeros(n_obs)
    ne = lin.ne
    cov_e = m.copy()
    if ne:
        ki = np.where(lin.ek_ki >= 0, lin.ek_ki, dk)
        g = _gather_g(pad, ki, lin.ek_kv)                                   # (ne, L, L)
        w = np.where(lin.ek_obs >= 0, neq.weight[np.maximum(lin.ek_obs, 0)], 0.0)
        qm = np.einsum("tij,tlj,tl->til", m, lin.ek_a, w)                  # (ne, 3, L)
        cov_e = m + np.einsum("til,tlm,tjm->tij", qm, g, qm)
        cov_e = (cov_e + np.swapaxes(cov_e, 1, 2)) / 2
        a = lin.ek_a
        q1 = np.einsum("tli,tij,tlj->tl", a, cov_e, a)
        aq = np.einsum("tmi,til->tml", a, qm)                              # a_m' Q (ne, L, L)
        q2 = np.einsum("tml,tlm->tm", aq, g)                               # a_m' Q G[:, m]
        q3 = np.einsum("tmm->tm", g)
        h = q1 - 2 * q2 + q3
        ok = lin.ek_obs >= 0
        lev[lin.ek_obs[ok]] = h[ok]
        if lin.se_obs.size:
            lev[lin.se_obs] = cov_e[lin.se_blk, lin.se_coord, lin.se_coord] * lin.se_val**2
    if lin.kk_obs.size:
        ki = np.where(lin.kk_ki >= 0, lin.kk_ki, dk)
        blk = pad[ki[:, :, None], ki[:, None, :]]
        lev[lin.kk_obs] = np.einsum("qa,qab,qb->q", lin.kk_kv, blk, lin.kk_kv)
    return Covariance(cov_kk=cov_kk, cov_e=cov_e, leverage=lev)
