"""Geometry helpers for system calibration: planes, rigid alignment, embeddings, ellipsoids.

Positions are (n, 3) arrays in metres unless stated otherwise.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class Plane:
    """Best-fit plane of a point set: ``centroid`` (3,), unit ``normal`` (3,) with normal[2] >= 0.

    ``rms_m`` is the RMS distance of the points from the plane, ``spread_m`` (3,) the
    singular values of the centred points divided by sqrt(n) (RMS extent along the principal
    axes, largest first); ``spread_m[1]`` near zero means the points are nearly collinear.
    """

    centroid: np.ndarray
    normal: np.ndarray
    rms_m: float
    spread_m: np.ndarray

    def height(self, points: np.ndarray) -> np.ndarray:
        """Signed distance of (k, 3) points above the plane [m] (k,)."""
        return (np.asarray(points) - self.centroid) @ self.normal

    def reflect(self, points: np.ndarray) -> np.ndarray:
        """Mirror image of (k, 3) points across the plane."""
        p = np.asarray(points, dtype=float)
        return p - 2.0 * np.outer(self.height(p), self.normal)


def fit_plane(points: np.ndarray) -> Plane:
    """Least-squares plane through (k >= 3, 3) points (SVD of the centred points)."""
    p = np.asarray(points, dtype=float).reshape(-1, 3)
    c = p.mean(axis=0)
    _, s, vt = np.linalg.svd(p - c, full_matrices=False)
    spread = np.zeros(3)
    spread[: s.size] = s / np.sqrt(max(p.shape[0], 1))
    normal = vt[-1] if vt.shape[0] == 3 else np.array([0.0, 0.0, 1.0])
    if normal[2] < 0:
        normal = -normal
    return Plane(centroid=c, normal=normal, rms_m=float(spread[2]), spread_m=spread)


def kabsch(src: np.ndarray, dst: np.ndarray, reflect: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Rigid transform (R, t) minimising sum |R src + t - dst|^2 over (k, 3) point pairs.

    With ``reflect`` the determinant of R is forced to -1 (the mirror-image fit), otherwise
    to +1 (a proper rotation).
    """
    a = np.asarray(src, dtype=float)
    b = np.asarray(dst, dtype=float)
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    h = (a - ca).T @ (b - cb)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    want = -1.0 if reflect else 1.0
    fix = np.diag([1.0, 1.0, d * want])
    r = vt.T @ fix @ u.T
    return r, cb - r @ ca


def classical_mds(d_m: np.ndarray, dim: int) -> tuple[np.ndarray, np.ndarray]:
    """Classical (Torgerson) MDS of a complete (n, n) distance matrix.

    Returns the (n, dim) embedding and the eigenvalues of the centred Gram matrix
    (descending, all of them) so the caller can judge the dimension.
    """
    d2 = np.asarray(d_m, dtype=float) ** 2
    n = d2.shape[0]
    j = np.eye(n) - 1.0 / n
    b = -0.5 * j @ d2 @ j
    w, v = np.linalg.eigh((b + b.T) / 2)
    order = np.argsort(w)[::-1]
    w, v = w[order], v[:, order]
    x = v[:, :dim] * np.sqrt(np.clip(w[:dim], 0.0, None))
    return x, w


def smacof(d_m: np.ndarray, weight: np.ndarray, x0: np.ndarray, iterations: int = 300,
           tol: float = 1e-6) -> np.ndarray:
    """Weighted stress majorisation (SMACOF) from the start ``x0`` (n, dim).

    Minimises sum_{i<j} w_ij (|x_i - x_j| - d_ij)^2; pairs with weight 0 (not measured)
    do not count. Dense: for up to a few hundred points.
    """
    w = np.asarray(weight, dtype=float)
    d = np.where(w > 0, np.asarray(d_m, dtype=float), 0.0)
    x = np.asarray(x0, dtype=float).copy()
    n = x.shape[0]
    v = -w.copy()
    np.fill_diagonal(v, 0.0)
    np.fill_diagonal(v, -v.sum(axis=1))
    # V is singular (translations); the pseudo-inverse via the rank-one fix of De Leeuw.
    vp = np.linalg.inv(v + 1.0 / n) - 1.0 / n
    prev = np.inf
    for it in range(iterations):
        g = x @ x.T
        sq = np.diag(g)
        dist = np.sqrt(np.maximum(sq[:, None] + sq[None, :] - 2 * g, 0.0))
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(dist > 1e-12, w * d / dist, 0.0)
        b = -ratio
        np.fill_diagonal(b, 0.0)
        np.fill_diagonal(b, -b.sum(axis=1))
        if it % 10 == 0:
            # Majorisation decreases the stress monotonically; check it now and then.
            stress = float((w * (dist - d) ** 2).sum()) / 2
            if prev - stress < tol * max(prev, 1e-12):
                break
            prev = stress
        x = vp @ (b @ x)
    return x


def robust_smacof(d_m: np.ndarray, weight: np.ndarray, x0: np.ndarray, rounds: int = 3,
                  iterations: int = 80) -> np.ndarray:
    """SMACOF with Huber reweighting: pairs whose fitted distance misses the measured one by
    more than 2.5 robust sigmas (1.4826 MAD) get weight c / |residual| (NLOS ranges)."""
    w0 = np.asarray(weight, dtype=float)
    w = w0.copy()
    x = smacof(d_m, w, x0, iterations=iterations)
    known = w0 > 0
    for _ in range(rounds):
        dist = np.sqrt(((x[:, None, :] - x[None, :, :]) ** 2).sum(axis=2))
        res = np.abs(dist - d_m)[known]
        c = max(2.5 * 1.4826 * float(np.median(res)), 1e-3)
        scale = np.ones_like(w0)
        scale[known] = np.minimum(1.0, c / np.maximum(res, 1e-12))
        w = w0 * scale
        x = smacof(d_m, w, x, iterations=iterations)
    return x


def complete_lower_bound(d_m: np.ndarray, known: np.ndarray) -> np.ndarray:
    """Fill unknown entries of a distance matrix with the triangle-inequality lower bound.

    For an unmeasured pair (i, j): max_k |d_ik - d_jk| over devices k measured to both.
    Pairs without a common neighbour keep NaN. Shortest paths overestimate tag-to-tag
    distances under ceiling-mounted anchors by metres; this bound does not.
    """
    d = np.where(known, d_m, np.nan)
    n = d.shape[0]
    out = d.copy()
    chunk = max(1, int(4e6 // max(n * n, 1)))
    for start in range(0, n, chunk):
        rows = slice(start, min(n, start + chunk))
        diff = np.abs(d[rows, None, :] - d[None, :, :])  # (r, n, k)
        with np.errstate(all="ignore"):
            lb = np.nanmax(np.where(np.isnan(diff), -np.inf, diff), axis=2)
        lb[~np.isfinite(lb)] = np.nan
        block = out[rows]
        fill = ~known[rows] & np.isfinite(lb)
        block[fill] = lb[fill]
        out[rows] = block
    np.fill_diagonal(out, 0.0)
    return out


def ellipsoid_axes(cov: np.ndarray, k: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """Principal semi-axes of k-sigma ellipsoids from (..., 3, 3) covariances (SVD).

    Returns lengths (..., 3) [m], largest first, and directions (..., 3, 3) with the axis
    directions as columns.
    """
    c = np.asarray(cov, dtype=float)
    u, s, _ = np.linalg.svd((c + np.swapaxes(c, -1, -2)) / 2)
    return k * np.sqrt(np.clip(s, 0.0, None)), u


def rigid_modes(points: np.ndarray) -> np.ndarray:
    """Infinitesimal rigid motions of (n, 3) points: (n, 3, 6), translations x, y, z then
    rotations about x, y, z through the centroid (the gauge freedom of range-only data)."""
    p = np.asarray(points, dtype=float)
    q = p - p.mean(axis=0)
    n = p.shape[0]
    g = np.zeros((n, 3, 6))
    g[:, 0, 0] = g[:, 1, 1] = g[:, 2, 2] = 1.0
    for k in range(3):
        axis = np.zeros(3)
        axis[k] = 1.0
        g[:, :, 3 + k] = np.cross(axis, q)
    scale = max(float(np.sqrt((q**2).sum(axis=1).mean())), 1e-9)
    g[:, :, 3:] /= scale
    return g


def multilaterate(anchors_m: np.ndarray, ranges_m: np.ndarray, valid: np.ndarray,
                  down: np.ndarray | None = None, iterations: int = 8) -> np.ndarray:
    """Positions of many points from ranges to known anchors, batched.

    Parameters
    ----------
    anchors_m : (p, k, 3) anchor positions per point (padded).
    ranges_m : (p, k) ranges [m].
    valid : (p, k) bool, which entries are real (each point needs >= 3).
    down : (3,) unit vector; of the two mirror solutions about the anchors' plane the one on
        this side is taken (tags below ceiling anchors). Default -z.
    iterations : Gauss-Newton iterations after the linear start.

    Returns (p, 3) positions. The start solves the linearised system
    r_i^2 - |a_i|^2 = -2 a_i . x + |x|^2 in the anchors' plane coordinates, then puts the
    point on the ``down`` side at the height that fits |x|^2.
    """
    a = np.asarray(anchors_m, dtype=float)
    r = np.asarray(ranges_m, dtype=float)
    v = np.asarray(valid, dtype=bool)
    dn = np.array([0.0, 0.0, -1.0]) if down is None else np.asarray(down, dtype=float)
    p, k, _ = a.shape
    w = v.astype(float)
    cnt = np.maximum(w.sum(axis=1), 1.0)
    c = (a * w[:, :, None]).sum(axis=1) / cnt[:, None]
    q = (a - c[:, None, :]) * w[:, :, None]
    # Per-point plane basis: normal from the smallest singular vector, oriented against ``down``.
    _, _, vt = np.linalg.svd(q)
    nrm = vt[:, 2, :]
    flip = (nrm @ dn) > 0
    nrm[flip] = -nrm[flip]
    e1, e2 = vt[:, 0, :], vt[:, 1, :]
    u1 = np.einsum("pkc,pc->pk", q, e1)
    u2 = np.einsum("pkc,pc->pk", q, e2)
    # r^2 - |a|^2 = -2 a.x + s with s = |x|^2 (planar anchors: the normal part is in s).
    m = np.stack([-2 * u1, -2 * u2, np.ones((p, k))], axis=2) * w[:, :, None]
    rhs = (r**2 - u1**2 - u2**2) * w
    mtm = np.einsum("pki,pkj->pij", m, m) + 1e-9 * np.eye(3)
    sol = np.linalg.solve(mtm, np.einsum("pki,pk->pi", m, rhs)[:, :, None])[:, :, 0]
    h2 = sol[:, 2] - sol[:, 0] ** 2 - sol[:, 1] ** 2
    h = np.sqrt(np.clip(h2, 0.0, None))
    base = c + sol[:, :1] * e1 + sol[:, 1:2] * e2
    x_down, cost_down = _gauss_newton(base - h[:, None] * nrm, a, r, w, iterations)
    x_up, cost_up = _gauss_newton(base + h[:, None] * nrm, a, r, w, iterations)
    # Near-coplanar anchors cannot tell the two apart: take the ``down`` side unless the
    # other fits clearly better (anchors spread in height).
    side_down = np.einsum("pc,pc->p", x_down - c, nrm) <= 0
    side_up = np.einsum("pc,pc->p", x_up - c, nrm) <= 0
    score_down = np.where(side_down, cost_down, 2.0 * cost_down)
    score_up = np.where(side_up, cost_up, 2.0 * cost_up)
    take_up = score_up < 0.5 * score_down
    return np.where(take_up[:, None], x_up, x_down)


def _gauss_newton(x: np.ndarray, a: np.ndarray, r: np.ndarray, w: np.ndarray,
                  iterations: int) -> tuple[np.ndarray, np.ndarray]:
    """Batched damped Gauss-Newton for point positions; returns (x, sum of squared residuals)."""
    x = x.copy()
    for _ in range(iterations):
        diff = x[:, None, :] - a
        dist = np.maximum(np.sqrt((diff**2).sum(axis=2)), 1e-9)
        jac = diff / dist[:, :, None] * w[:, :, None]
        res = (r - dist) * w
        jtj = np.einsum("pki,pkj->pij", jac, jac)
        lam = 1e-6 * np.trace(jtj, axis1=1, axis2=2)[:, None, None] + 1e-12
        step = np.linalg.solve(jtj + lam * np.eye(3), np.einsum("pki,pk->pi", jac, res)[:, :, None])
        x = x + step[:, :, 0]
    dist = np.sqrt(((x[:, None, :] - a) ** 2).sum(axis=2))
    return x, (((r - dist) * w) ** 2).sum(axis=1)
