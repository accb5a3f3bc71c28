"""The Schur complement term N_KE M N_EK of the block normal equations (app.core.topology.covariance)
for large sites, formed by groups of tag stops that share their anchors.

With M_t = Q_t Q_t' (Cholesky of tag t's 3 x 3 block inverse) and C_t = N_Kt Q_t, whose rows
are the link rows k_l scaled by w_l a_l' Q_t, the term is sum_t C_t C_t'. Tags that range to
the same anchors are grouped once per model (greedy, by shared K columns); each group adds
one small dense product over its own K columns. ``lin`` is an
:class:`app.core.topology.covariance.Linearised`.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np


def schur_term_sparse(lin, link_w: np.ndarray, m: np.ndarray) -> np.ndarray:
    """N_KE M N_EK as one sparse product C C', with C = N_KE Q_t per tag block and
    M_t = Q_t Q_t' (Cholesky): C keeps the sparsity of N_KE, whose block for tag t holds the
    link rows k_l w_l a_l'. The former form of :func:`schur_term` (same value), kept as
    its reference (tests, ``make bench``)."""
    import scipy.sparse as sp

    ne, big_l, q = lin.ek_ki.shape
    dk = lin.dk
    aq = _weighted_factor_rows(lin, link_w, m)
    t_idx = np.broadcast_to(np.arange(ne)[:, None, None, None], (ne, big_l, q, 3))
    rows = np.broadcast_to(lin.ek_ki[:, :, :, None], t_idx.shape)
    cols = 3 * t_idx + np.arange(3)
    vals = lin.ek_kv[:, :, :, None] * aq[:, :, None, :]
    keep = (rows >= 0) & (vals != 0)
    c = sp.csr_matrix((vals[keep], (rows[keep], cols[keep])), shape=(dk, 3 * ne))
    return (c @ c.T).toarray()


def _weighted_factor_rows(lin, link_w: np.ndarray, m: np.ndarray) -> np.ndarray:
    """w_l a_l' Q_t per link (ne, L, 3), with M_t = Q_t Q_t' (Cholesky)."""
    qf = np.linalg.cholesky(m)
    return np.einsum("tli,tij->tlj", lin.ek_a, qf) * link_w[:, :, None]


#: Tags per group of :func:`schur_term` (fastest of 4..64 on the 200-anchor warehouse).
GROUP_TAGS = 16


@dataclass(eq=False)
class _TilePlan:
    """Tags in groups that share most of their K columns (:func:`_tile_plan`).

    ``c_index`` (ne * L * q * 3,): where each link value of C goes in one flat buffer of
    per-group blocks; ``blocks``: (offset, rows, tags, flat S indices) per group, a block
    being (rows x 3 tags) with a last trash row for padding."""

    key: object
    c_index: np.ndarray
    size: int
    blocks: list


_plans: dict[int, _TilePlan] = {}


def _tile_plan(ki: np.ndarray, dk: int) -> _TilePlan:
    """Greedy grouping of the tags by shared K columns: a seed tag and the ungrouped tags
    that share most columns with it (one incidence product). Cached per ``ki`` array (the
    structure of one model, the same for every linearisation)."""
    plan = _plans.get(id(ki))
    if plan is not None and plan.key() is ki:
        return plan
    ne, big_l, q = ki.shape
    kk = np.where(ki >= 0, ki, dk)
    inc = np.zeros((ne, dk + 1), dtype=np.float32)
    inc[np.broadcast_to(np.arange(ne)[:, None, None], ki.shape).ravel(), kk.ravel()] = 1.0
    inc[:, dk] = 0.0
    overlap = inc @ inc.T
    left = np.ones(ne, dtype=bool)
    c_index = np.full(ki.shape + (3,), -1, dtype=np.int64)
    blocks, off = [], 0
    for seed in range(ne):
        if not left[seed]:
            continue
        n = min(GROUP_TAGS, int(left.sum()))
        share = np.where(left, overlap[seed], -1.0)
        share[seed] = np.inf                     # the seed itself, whatever its ties
        members = np.sort(np.argpartition(-share, n - 1)[:n])
        left[members] = False
        cols = np.unique(kk[members])
        cols = cols[cols < dk]
        local = np.full(dk + 1, cols.size, dtype=np.int64)
        local[cols] = np.arange(cols.size)
        ng = members.size
        c_index[members] = (off + local[kk[members]][..., None] * (3 * ng)
                            + 3 * np.arange(ng)[:, None, None, None] + np.arange(3))
        blocks.append((off, cols.size + 1, ng, (cols[:, None] * dk + cols).ravel()))
        off += (cols.size + 1) * 3 * ng
    plan = _TilePlan(key=weakref.ref(ki), c_index=c_index.ravel(), size=off, blocks=blocks)
    for k in [k for k, p in list(_plans.items()) if p.key() is None]:
        _plans.pop(k, None)            # another thread may have purged it
    _plans[id(ki)] = plan
    return plan


def schur_term(lin, link_w: np.ndarray, m: np.ndarray) -> np.ndarray:
    """N_KE M N_EK = sum_t C_t C_t' (C_t = N_Kt Q_t, M_t = Q_t Q_t') for large sites, by
    groups of tags that share their anchors: one small dense product per group over the
    group's K columns only (a tenth of the flops of the full C C', no sparse bookkeeping)."""
    dk = lin.dk
    plan = _tile_plan(lin.ek_ki, dk)
    aq = _weighted_factor_rows(lin, link_w, m)
    vals = lin.ek_kv[:, :, :, None] * aq[:, :, None, :]           # (ne, L, q, 3)
    buf = np.bincount(plan.c_index, vals.ravel(), minlength=plan.size)
    out = np.zeros(dk * dk)
    for off, rows, ng, flat in plan.blocks:
        c = buf[off:off + rows * 3 * ng].reshape(rows, 3 * ng)[:-1]
        out[flat] += (c @ c.T).ravel()                  # unique indices within a group
    return out.reshape(dk, dk)
