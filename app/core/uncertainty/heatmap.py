"""Tag localization uncertainty over a grid (paper eq. 18) and the anchors' 3-sigma ellipsoids.

Eq. 18 gives, for a tag at t seeing m anchors,

    Cov[t]^-1 = s^-2 Jt'Jt - s^-2 Jt'Ja (Ca^-1 + s^-2 Ja'Ja)^-1 s^-2 Ja'Jt

(s = sigma_UWB, Jt (m, 3) and Ja (m, 3n) the Jacobians of the anchor-tag distances, Ca the
anchors' joint covariance). With the Woodbury identity this is exactly

    Cov[t]^-1 = Jt' (s^2 I + Ja Ca Ja')^-1 Jt,

an m x m solve per point in which G = Ja Ca Ja' (G_ij = u_i' Ca_ij u_j, u_i the unit vector
from anchor i to t) is the anchors' uncertainty seen along the lines of sight. The map shows
3 sqrt(lambda_max) of the xy block of Cov[t]; points that see fewer than 3 anchors within the
radio range are "not covered" (NaN).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from app.core.topology import geometry as geo
from app.errors import InputError

#: Up to this many anchors every grid point uses all of them (masked); above, the visible
#: ones are gathered per point.
_FULL_ANCHORS = 24
_CHUNK_POINTS = 8192
_CHUNK_FLOATS = 4_000_000


@dataclass(frozen=True, eq=False)
class HeatmapGrid:
    """x_m (nx,), y_m (ny,) cell centres [m]; sigma3_m (ny, nx) [m], NaN = not covered;
    visible (ny, nx) number of anchors in range; z_m the height; radio_range_m the range used."""

    x_m: np.ndarray
    y_m: np.ndarray
    z_m: float
    sigma3_m: np.ndarray
    visible: np.ndarray
    radio_range_m: float
    step_m: float


def _chol_solve_quadratic(r: np.ndarray, u: np.ndarray) -> np.ndarray:
    """U' R^-1 U for stacked SPD R (P, m, m) and U (P, m, 3), by a vectorised Cholesky."""
    p, m, _ = r.shape
    low = np.zeros_like(r)
    for j in range(m):
        d = r[:, j, j] - np.einsum("pk,pk->p", low[:, j, :j], low[:, j, :j])
        d = np.sqrt(np.maximum(d, 1e-300))
        low[:, j, j] = d
        if j + 1 < m:
            low[:, j + 1:, j] = (r[:, j + 1:, j]
                                 - np.einsum("pik,pk->pi", low[:, j + 1:, :j], low[:, j, :j])) / d[:, None]
    y = np.zeros_like(u)
    for i in range(m):
        y[:, i] = (u[:, i] - np.einsum("pk,pkc->pc", low[:, i, :i], y[:, :i])) / low[:, i, i, None]
    return np.einsum("pmi,pmj->pij", y, y)


def _info_all_anchors(pts: np.ndarray, a: np.ndarray, cov: np.ndarray, s2: float,
                      radio_range_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Tag information J_t' (s^2 I + G)^-1 J_t (P, 3, 3) for a block of points seeing any of
    the n anchors; points on the last axis so every step is a long vector operation, and
    every step writes in place (the map is bound by memory traffic, not arithmetic). The
    dtype of ``pts`` is kept (float32 halves the memory traffic of a display map)."""
    n = a.shape[0]
    p = pts.shape[0]
    u = np.empty((n, 3, p), dtype=pts.dtype)
    np.subtract(pts.T[None, :, :], a[:, :, None], out=u)
    dist = np.square(u).sum(axis=1)
    np.sqrt(dist, out=dist)
    vis = dist <= radio_range_m
    np.maximum(dist, 1e-12, out=dist)
    scale = np.reciprocal(dist, out=dist)
    if not vis.all():
        scale *= vis
    u *= scale[:, None, :]
    uf = u.reshape(3 * n, p)
    # R = s^2 I + G in its lower triangle r[i, j] (i >= j): G_ij = u_i' C_ij u_j
    r = np.empty((n, n, p), dtype=u.dtype)
    for j in range(n):
        y = cov[3 * j:, 3 * j:3 * j + 3] @ u[j]           # rows i >= j
        y *= uf[3 * j:]
        y3 = y.reshape(n - j, 3, p)
        col = r[j:, j]
        np.add(y3[:, 0], y3[:, 1], out=col)
        col += y3[:, 2]
        r[j, j] += s2
    # right-looking Cholesky R = L L' in place: r[i, j] becomes L_ij
    for j in range(n):
        d = r[j, j]
        np.maximum(d, 1e-30, out=d)
        np.sqrt(d, out=d)
        if j + 1 < n:
            inv = np.reciprocal(d)
            col = r[j + 1:, j]
            col *= inv
            for k in range(j + 1, n):
                # trailing update of column k: r[i, k] -= l_ij l_kj for i >= k
                r[k:, k] -= col[k - j - 1:] * col[k - j - 1]
    # y = L^-1 J_t, so that J_t' R^-1 J_t = y' y
    y = np.empty((n, 3, p), dtype=u.dtype)
    for i in range(n):
        v = u[i].copy()
        for k in range(i):
            v -= r[i, k] * y[k]
        v /= r[i, i]
        y[i] = v
    info = np.einsum("iap,ibp->pab", y, y)
    return info.astype(np.float64), vis.sum(axis=0)


def _sigma3_from_info(info: np.ndarray) -> np.ndarray:
    """3 sqrt(largest eigenvalue) of the xy block of info^-1 (P, 3, 3); NaN if singular."""
    a, b, c = info[:, 0, 0], info[:, 0, 1], info[:, 0, 2]
    d, e, f = info[:, 1, 1], info[:, 1, 2], info[:, 2, 2]
    c00 = d * f - e * e
    c01 = c * e - b * f
    c11 = a * f - c * c
    det = a * c00 + b * c01 + c * (b * e - c * d)
    scale = np.maximum(np.abs(a) + np.abs(d) + np.abs(f), 1e-300)
    ok = det > 1e-12 * scale**3
    with np.errstate(divide="ignore", invalid="ignore"):
        sxx, sxy, syy = c00 / det, c01 / det, c11 / det
        half = 0.5 * (sxx + syy)
        lam = half + np.sqrt(np.maximum(0.25 * (sxx - syy) ** 2 + sxy**2, 0.0))
        out = 3.0 * np.sqrt(np.maximum(lam, 0.0))
    return np.where(ok, out, np.nan)


def localization_sigma3(anchors_m: np.ndarray, anchor_cov_m2: np.ndarray, sigma_uwb_m: float,
                        points_m: np.ndarray, radio_range_m: float = math.inf,
                        dtype=np.float64) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 18 at many points, vectorised.

    Parameters
    ----------
    anchors_m : (n, 3) anchor positions. anchor_cov_m2 : (3n, 3n) their joint covariance.
    sigma_uwb_m : range sigma. points_m : (P, 3) tag positions. radio_range_m : anchors
        farther than this are not seen.

    dtype : float64, or float32 for maps (about 1e-6 relative, twice as fast; sites up to
        24 anchors).

    Returns sigma3 (P,) [m] (NaN where fewer than 3 anchors are in range or the geometry is
    singular) and the number of anchors in range (P,).
    """
    a = np.asarray(anchors_m, dtype=float).reshape(-1, 3)
    n = a.shape[0]
    cov = np.asarray(anchor_cov_m2, dtype=float).reshape(3 * n, 3 * n)
    c4 = cov.reshape(n, 3, n, 3)
    pts = np.asarray(points_m, dtype=float).reshape(-1, 3)
    out = np.full(pts.shape[0], np.nan)
    vis_count = np.zeros(pts.shape[0], dtype=np.int64)
    s2 = float(sigma_uwb_m) ** 2
    if n <= _FULL_ANCHORS:
        for start in range(0, pts.shape[0], _CHUNK_POINTS):
            stop = min(pts.shape[0], start + _CHUNK_POINTS)
            info, cnt = _info_all_anchors(pts[start:stop].astype(dtype), a.astype(dtype),
                                          cov.astype(dtype), s2, radio_range_m)
            out[start:stop] = np.where(cnt >= 3, _sigma3_from_info(info), np.nan)
            vis_count[start:stop] = cnt
        return out, vis_count
    start = 0
    while start < pts.shape[0]:
        # gather the anchors each point sees; the chunk is sized to the widest point
        probe = pts[start:start + 256]
        width = int((np.linalg.norm(probe[:, None, :] - a[None], axis=2) <= radio_range_m)
                    .sum(axis=1).max())
        take = max(1, int(_CHUNK_FLOATS // (9 * max(width, 1) ** 2)))
        p = pts[start:start + take]
        diff = p[:, None, :] - a[None, :, :]
        dist = np.sqrt((diff**2).sum(axis=2))
        vis = dist <= radio_range_m
        cnt = vis.sum(axis=1)
        width = max(int(cnt.max()), 1)
        idx = np.argsort(~vis, axis=1, kind="stable")[:, :width]
        mask = np.take_along_axis(vis, idx, axis=1)
        u = np.take_along_axis(diff, idx[:, :, None], axis=1)
        du = np.take_along_axis(dist, idx, axis=1)
        u = u / np.maximum(du, 1e-12)[:, :, None] * mask[:, :, None]
        cg = c4[idx[:, :, None], :, idx[:, None, :], :]            # (P, m, m, 3, 3)
        g = np.einsum("pia,pijab,pjb->pij", u, cg, u, optimize=True)
        r = g + s2 * np.eye(width)[None]
        info = _chol_solve_quadratic(r, u)
        stop = start + p.shape[0]
        out[start:stop] = np.where(cnt >= 3, _sigma3_from_info(info), np.nan)
        vis_count[start:stop] = cnt
        start = stop
    return out, vis_count


def sigma3_naive(anchors_m: np.ndarray, anchor_cov_m2: np.ndarray, sigma_uwb_m: float,
                 point_m: np.ndarray, radio_range_m: float = math.inf) -> float:
    """Eq. 18 exactly as written, for one point (reference for tests and benchmarks)."""
    a = np.asarray(anchors_m, dtype=float)
    t = np.asarray(point_m, dtype=float)
    d = np.linalg.norm(t - a, axis=1)
    vis = np.flatnonzero(d <= radio_range_m)
    if vis.size < 3:
        return float("nan")
    n = a.shape[0]
    jt = (t - a[vis]) / d[vis, None]
    ja = np.zeros((vis.size, 3 * n))
    for row, i in enumerate(vis):
        ja[row, 3 * i:3 * i + 3] = -jt[row]
    s2 = sigma_uwb_m**2
    inner = np.linalg.inv(np.linalg.inv(anchor_cov_m2) + ja.T @ ja / s2)
    info = jt.T @ jt / s2 - (jt.T @ ja / s2) @ inner @ (ja.T @ jt / s2)
    cov_t = np.linalg.inv(info)
    return float(3.0 * np.sqrt(np.linalg.eigvalsh(cov_t[:2, :2]).max()))


def _nice_step(extent_m: float, cells: int = 200) -> float:
    """The 1, 2, 2.5 or 5 x 10^k step closest (in ratio) to extent / cells."""
    raw = max(extent_m, 1e-3) / cells
    mag = 10.0 ** math.floor(math.log10(raw))
    steps = [f * mag for f in (1.0, 2.0, 2.5, 5.0, 10.0)]
    return min(steps, key=lambda v: abs(math.log(v / raw)))


#: Most cells one map may have (2000 x 2000; the default is about 200 along the longer side).
MAX_CELLS = 4_000_000


def default_bounds(anchors_m: np.ndarray) -> tuple[float, float, float, float]:
    """The anchors' xy bounding box grown by 5 % of its size on every side (at least 0.5 m)."""
    a = np.asarray(anchors_m)
    x0, y0 = a[:, 0].min(), a[:, 1].min()
    x1, y1 = a[:, 0].max(), a[:, 1].max()
    mx = max(0.05 * (x1 - x0), 0.5)
    my = max(0.05 * (y1 - y0), 0.5)
    return (x0 - mx, x1 + mx, y0 - my, y1 + my)


def grid(anchors_m: np.ndarray, anchor_cov_m2: np.ndarray, sigma_uwb_m: float,
         z_m: float, bounds: tuple[float, float, float, float] | None = None,
         step_m: float | None = None, radio_range_m: float = math.inf,
         dtype=np.float32) -> HeatmapGrid:
    """Eq. 18 over a regular grid at height ``z_m``; see :class:`HeatmapGrid`.

    ``bounds`` (x0, x1, y0, y1) default: :func:`default_bounds`; ``step_m`` default: about
    200 cells along the longer side, the nearest 1, 2, 2.5 or 5 x 10^k m. Computed in single
    precision by default (a map: about 1e-6 relative); ``dtype=np.float64`` for exact work.
    """
    b = default_bounds(anchors_m) if bounds is None else tuple(float(v) for v in bounds)
    x0, x1, y0, y1 = b
    if not (np.all(np.isfinite(b)) and x1 > x0 and y1 > y0):
        raise InputError(f"bounds must be X0,X1,Y0,Y1 with X0 < X1 and Y0 < Y1, not {b}")
    step = _nice_step(max(x1 - x0, y1 - y0)) if step_m is None else float(step_m)
    if not (math.isfinite(step) and step > 0):
        raise InputError(f"step must be a positive distance in metres, not {step_m}")
    nx = int(math.floor((x1 - x0) / step + 1e-9)) + 1
    ny = int(math.floor((y1 - y0) / step + 1e-9)) + 1
    if nx * ny > MAX_CELLS:
        raise InputError(f"a {nx} x {ny} grid is too large; use a larger step")
    xs = x0 + step * np.arange(nx)
    ys = y0 + step * np.arange(ny)
    gx, gy = np.meshgrid(xs, ys)
    pts = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, float(z_m))])
    s3, vis = localization_sigma3(anchors_m, anchor_cov_m2, sigma_uwb_m, pts, radio_range_m,
                                  dtype=dtype)
    return HeatmapGrid(x_m=xs, y_m=ys, z_m=float(z_m), sigma3_m=s3.reshape(ny, nx),
                       visible=vis.reshape(ny, nx), radio_range_m=float(radio_range_m),
                       step_m=step)


@dataclass(frozen=True, eq=False)
class Ellipsoid:
    """k-sigma ellipsoid of one anchor: centre (3,), semi-axes (3,) [m] largest first with
    directions (3, 3) as columns (SVD of the 3 x 3 marginal), and its shadow on the xy plane:
    semi-axes (2,) [m] and the angle [rad] of the major axis from +x."""

    id: str
    center_m: np.ndarray
    semi_axes_m: np.ndarray
    axes: np.ndarray
    xy_semi_axes_m: np.ndarray
    xy_angle_rad: float


def ellipsoids(ids, centers_m: np.ndarray, marginals_m2: np.ndarray, k: float = 3.0) -> list[Ellipsoid]:
    """k-sigma ellipsoids (paper Fig. 8) from per-device 3 x 3 covariances."""
    lengths, dirs = geo.ellipsoid_axes(marginals_m2, k)
    xy, xy_dirs = geo.ellipsoid_axes(np.asarray(marginals_m2)[:, :2, :2], k) if len(ids) else ([], [])
    out = []
    for i, d in enumerate(ids):
        ang = math.atan2(xy_dirs[i][1, 0], xy_dirs[i][0, 0])
        out.append(Ellipsoid(id=d, center_m=np.asarray(centers_m[i], dtype=float),
                             semi_axes_m=lengths[i], axes=dirs[i], xy_semi_axes_m=xy[i],
                             xy_angle_rad=ang))
    return out


def _anchor_arrays(result) -> tuple[np.ndarray, np.ndarray]:
    pos = np.array([result.positions_m[result.ids.index(a)] for a in result.anchor_ids])
    return pos, np.asarray(result.anchor_cov_m2, dtype=float)


def default_height(result) -> float:
    """Median height of the result's tag stops; without tag stops 1 m below the lowest anchor."""
    tags = [k for k, r in enumerate(result.roles) if r == "tag"]
    if tags:
        return float(np.median(result.positions_m[tags, 2]))
    return float(np.min(result.positions_m[:, 2]) - 1.0)


def heatmap_grid(result, bounds=None, step_m: float | None = None, z_m: float | None = None,
                 radio_range_m: float | None = None) -> HeatmapGrid:
    """Eq. 18 map of a topology result (see :func:`grid`); defaults: ``z_m`` from
    :func:`default_height`, ``radio_range_m`` the longest range of the solve (no limit when
    unknown)."""
    pos, cov = _anchor_arrays(result)
    if pos.shape[0] < 3:
        raise InputError("the result has fewer than 3 anchors; no localization is possible")
    z = default_height(result) if z_m is None else float(z_m)
    rr = radio_range_m
    if rr is None:
        rr = result.max_range_m if np.isfinite(result.max_range_m) else math.inf
    if not (rr > 0):
        raise InputError(f"radio range must be a positive distance, not {rr}")
    return grid(pos, cov, result.sigma_uwb_m, z, bounds, step_m, float(rr))


def anchor_ellipsoids(result, k: float = 3.0) -> list[Ellipsoid]:
    """The anchors' k-sigma ellipsoids of a topology result."""
    pos, _ = _anchor_arrays(result)
    marg = np.array([result.marginals_m2[result.ids.index(a)] for a in result.anchor_ids])
    return ellipsoids(result.anchor_ids, pos, marg, k)
