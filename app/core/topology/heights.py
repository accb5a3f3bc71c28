"""Height honesty: anchors whose height is mirror-ambiguous across the tag stops' plane.

When every tag stop stands at (nearly) one height, an anchor's ranges to the tags fit its
position and its mirror image across the tags' plane alike; only its ranges to other anchors
(often NLOS) and the survey tell the two apart. Here each free anchor is refitted alone (the
other devices held) on both sides of the plane:

* :func:`side_choice` (during the solve): with a robust cost that forgives long ranges
  (NLOS) but not short ones, the side the site's evidence favours;
* :func:`ambiguous_anchors` (at the end): the least-squares delta chi2 of the mirror on the
  final inliers; below ``threshold`` the anchor is named, its reported z uncertainty widened
  to cover both heights, and a height survey asked for.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.core.topology import geometry as geo
from app.core.topology import nls
from app.core.topology.data import RangeData, Survey
from app.errors import InputError

#: Tag stops whose best-fit plane has an RMS below this are coplanar [m].
COPLANAR_RMS_M = 0.10
#: An anchor closer than this to the tags' plane has no distinct mirror image [m].
MIN_MIRROR_GAP_M = 0.10
#: Cauchy scale of the robust side test, in link sigmas.
CAUCHY_SCALE = 2.0


@dataclass(frozen=True)
class Mirror:
    """A free anchor's mirror test: device index, its mirrored position [m] and the cost of
    the mirror minus the cost at the estimate (delta chi2; negative: the mirror fits better)."""

    device: int
    mirror_m: np.ndarray
    delta: float


def tag_plane(x: np.ndarray, is_tag: np.ndarray, tag_var_m2: np.ndarray | None = None
              ) -> geo.Plane | None:
    """The tag stops' plane when they are (nearly) coplanar: within COPLANAR_RMS_M, or, with
    their variances along the plane's normal ``tag_var_m2`` (one per tag stop), within
    their uncertainty (chi2 of the heights above the plane at its 99 % point, roughly);
    else None."""
    if is_tag.sum() < 3:
        return None
    plane = geo.fit_plane(x[is_tag])
    if plane.spread_m[1] <= 0.5:
        return None
    if plane.rms_m < COPLANAR_RMS_M:
        return plane
    if tag_var_m2 is None:
        return None
    # a few stops may have absorbed NLOS ranges with their weak height: up to a fifth of
    # them are left out of the plane when that makes the others coplanar
    pts = x[is_tag]
    var = np.maximum(np.asarray(tag_var_m2, dtype=float), 1e-6)
    use = np.ones(pts.shape[0], dtype=bool)
    for _ in range(max(0, pts.shape[0] // 5) + 1):
        plane = geo.fit_plane(pts[use])
        z = plane.height(pts) ** 2 / var
        n = int(use.sum())
        if float(np.sum(z[use])) <= (n - 3) + 3.0 * np.sqrt(2.0 * max(n - 3, 1)):
            return plane
        if n - 1 < max(3, int(np.ceil(0.8 * pts.shape[0]))):
            break
        use[np.flatnonzero(use)[int(np.argmax(z[use]))]] = False
    return None


def _local_fit(x0: np.ndarray, partners: np.ndarray, r: np.ndarray, sig: np.ndarray,
               robust: bool, iterations: int = 12) -> tuple[np.ndarray, float]:
    """One device refitted alone to its ranges (partners held). Robust: long ranges (NLOS)
    with a Cauchy loss, short ones quadratic. Returns the position and its cost."""
    x = x0.copy()

    def cost_w(x):
        diff = x - partners
        d = np.maximum(np.linalg.norm(diff, axis=1), 1e-9)
        e = (r - d) / sig
        if robust:
            c = CAUCHY_SCALE
            long = e > 0
            rho = np.where(long, c * c * np.log1p((e / c) ** 2), e * e)
            w = np.where(long, 1.0 / (1.0 + (e / c) ** 2), 1.0)
        else:
            rho, w = e * e, np.ones_like(e)
        return float(rho.sum()), e, w, diff / d[:, None] / sig[:, None]

    cost, e, w, a = cost_w(x)
    for _ in range(iterations):
        n = (a * w[:, None]).T @ a + 1e-9 * np.eye(3)
        step = np.linalg.solve(n, (a * w[:, None]).T @ e)
        lam = 1.0
        while lam > 1e-3:
            c2, e2, w2, a2 = cost_w(x + lam * step)
            if c2 <= cost:
                break
            lam *= 0.5
        else:
            break
        x = x + lam * step
        done = cost - c2 < 1e-6 * max(cost, 1.0)
        cost, e, w, a = c2, e2, w2, a2
        if done:
            break
    return x, cost


def _other_side(plane: geo.Plane, here: np.ndarray, there: np.ndarray) -> bool:
    """Whether a refitted mirror image stayed on the other side of the plane, clearly apart."""
    h0, h1 = plane.height(np.vstack([here, there]))
    return bool(h0 * h1 < 0 and np.linalg.norm(there - here) >= MIN_MIRROR_GAP_M)


def _tests(model: nls.Model, x: np.ndarray, offset_m: float, free: np.ndarray,
           plane: geo.Plane, active: np.ndarray | None, robust: bool) -> list[Mirror]:
    npair = model.n_pairs
    act = np.ones(npair, dtype=bool) if active is None else active[:npair]
    out = []
    for k in np.flatnonzero(free):
        if abs(float(plane.height(x[k][None])[0])) < MIN_MIRROR_GAP_M / 2:
            continue
        sel = np.flatnonzero(act & ((model.pair_p == k) | (model.pair_q == k)))
        if sel.size < 4:
            continue
        other = np.where(model.pair_p[sel] == k, model.pair_q[sel], model.pair_p[sel])
        r = model.pair_r_m[sel] - offset_m
        sig = model.pair_sigma_m[sel]
        here, c0 = _local_fit(x[k], x[other], r, sig, robust)
        there, c1 = _local_fit(plane.reflect(x[k][None])[0], x[other], r, sig, robust)
        if not _other_side(plane, here, there):
            continue
        out.append(Mirror(device=int(k), mirror_m=there, delta=c1 - c0))
    return out


def ambiguous_anchors(model: nls.Model, x: np.ndarray, offset_m: float, free: np.ndarray,
                      is_tag: np.ndarray, active: np.ndarray, threshold: float,
                      tag_var_m2: np.ndarray | None = None) -> list[Mirror]:
    """Free anchors whose mirror image fits the final inliers within ``threshold`` of delta
    chi2 (least squares); [] when the tag stops are not coplanar."""
    plane = tag_plane(x, is_tag, tag_var_m2)
    if plane is None:
        return []
    # all ranges with the NLOS-aware loss: the final inliers were chosen on this side, and
    # the ranges rejected here may be the ones that favour the other
    return [m for m in _tests(model, x, offset_m, free, plane, None, True)
            if m.delta < threshold]


def _one_sided(s: np.ndarray) -> np.ndarray:
    """NLOS-aware loss of whitened range residuals: Cauchy for long ranges, quadratic for
    short ones."""
    c = CAUCHY_SCALE
    return np.where(s > 0, c * c * np.log1p((s / c) ** 2), s * s)


def nlos_cost(model: nls.Model, x: np.ndarray, offset_m: float) -> float:
    """The NLOS-aware robust cost of all ranges at ``x`` (see :func:`_one_sided`)."""
    d = np.linalg.norm(x[model.pair_p] - x[model.pair_q], axis=1)
    return float(_one_sided((model.pair_r_m - offset_m - d) / model.pair_sigma_m).sum())


#: Up to this many height-ambiguous anchors every combination of sides is tried.
MAX_EXHAUSTIVE = 14


def choose_sides(model: nls.Model, x: np.ndarray, offset_m: float, zfree: np.ndarray,
                 is_tag: np.ndarray, tag_var_m2: np.ndarray | None = None
                 ) -> list[tuple[int, np.ndarray]]:
    """Free anchors to move to the other side of the (coplanar) tag stops' plane so that all
    ranges fit best together (NLOS-aware robust cost), choosing the sides of all anchors
    jointly: a group of anchors mirrored together is consistent among itself, so single
    flips do not reveal it. Returns (device, position on the other side) pairs; [] without a coplanar tag
    plane or when the current sides are best."""
    plane = tag_plane(x, is_tag, tag_var_m2)
    if plane is None:
        return []
    h = plane.height(x)
    cand = np.flatnonzero(zfree & (np.abs(h) > MIN_MIRROR_GAP_M / 2))
    p, q = model.pair_p, model.pair_q
    r = model.pair_r_m - offset_m
    sig = model.pair_sigma_m
    # each candidate's other side: its mirror image refitted alone (robustly) to its ranges
    keep, alts = [], []
    for k in cand:
        sel = np.flatnonzero((p == k) | (q == k))
        if sel.size < 4:
            continue
        other = np.where(p[sel] == k, q[sel], p[sel])
        there, _ = _local_fit(plane.reflect(x[k][None])[0], x[other], r[sel], sig[sel], True)
        if _other_side(plane, x[k], there):
            keep.append(k)
            alts.append(there)
    cand = np.array(keep, dtype=np.int64)
    if cand.size == 0:
        return []
    opt = np.full(model.n, -1)
    opt[cand] = np.arange(cand.size)
    alt = np.array(alts)

    def pos(dev, side):
        out = x[dev].copy()
        m = (opt[dev] >= 0) & (side == 1)
        out[m] = alt[opt[dev][m]]
        return out

    def cost(a_side, b_side, sel):
        d = np.linalg.norm(pos(p[sel], a_side) - pos(q[sel], b_side), axis=1)
        return _one_sided((r[sel] - d) / sig[sel])

    nc = cand.size
    unary = np.zeros((nc, 2))
    one = np.flatnonzero((opt[p] >= 0) ^ (opt[q] >= 0))
    for side in (0, 1):
        s = np.full(one.size, side)
        c = cost(s, s, one)
        owner = np.where(opt[p[one]] >= 0, opt[p[one]], opt[q[one]])
        unary[:, side] = np.bincount(owner, weights=c, minlength=nc)
    both = np.flatnonzero((opt[p] >= 0) & (opt[q] >= 0))
    table = np.zeros((both.size, 2, 2))
    for sa in (0, 1):
        for sb in (0, 1):
            table[:, sa, sb] = cost(np.full(both.size, sa), np.full(both.size, sb), both)
    ia, ib = opt[p[both]], opt[q[both]]

    def energy(bits):
        e = unary[np.arange(nc), bits].sum(axis=-1) if bits.ndim == 1 else \
            unary[np.arange(nc)[None], bits].sum(axis=1)
        if both.size:
            if bits.ndim == 1:
                e = e + table[np.arange(both.size), bits[ia], bits[ib]].sum()
            else:
                e = e + table[np.arange(both.size)[None], bits[:, ia], bits[:, ib]].sum(axis=1)
        return e

    if nc <= MAX_EXHAUSTIVE:
        allbits = (np.arange(2 ** nc)[:, None] >> np.arange(nc)[None]) & 1
        e = energy(allbits)
        best = allbits[int(np.argmin(e))]
        e0 = float(e[0])
        e1 = float(e.min())
    else:
        best = np.zeros(nc, dtype=np.int64)
        e0 = e1 = float(energy(best))
        for _ in range(10):
            changed = False
            for k in range(nc):
                trial = best.copy()
                trial[k] ^= 1
                et = float(energy(trial))
                if et < e1 - 1e-9:
                    best, e1, changed = trial, et, True
            if not changed:
                break
    if e1 > e0 - 1.0:
        return []
    return [(int(cand[k]), alt[k]) for k in np.flatnonzero(best)]


def z_free(prep) -> np.ndarray:
    """Anchors whose height is not surveyed."""
    return ~prep.is_tag & ~np.isfinite(prep.survey_xyz[:, 2])


def ambiguity_notes(prep, done, amb) -> list[str]:
    if not amb:
        return []
    names = ", ".join(f"{prep.ids[m.device]} (z {done.fit.x[m.device, 2]:.2f} or "
                      f"{m.mirror_m[2]:.2f} m, delta chi2 {m.delta:.1f})" for m in amb)
    return [f"the tag stops stand at one height, so the heights of {names} are "
            "mirror-ambiguous across the tags' plane: the side the other ranges favour was "
            "kept and the z uncertainty widened to cover both; survey the heights of these "
            "anchors (a height-only survey row) or record tag stops at a second height"]


def widen(result, prep, done, amb) -> None:
    """Widen the z variance of height-ambiguous anchors so that 3 sigma covers the mirror."""
    for m in amb:
        dz = float(m.mirror_m[2] - done.fit.x[m.device, 2])
        extra = (dz / 2.5) ** 2
        k = result.ids.index(prep.ids[m.device])
        result.marginals_m2[k, 2, 2] += extra
        if prep.ids[m.device] in result.anchor_ids:
            a = result.anchor_ids.index(prep.ids[m.device])
            result.anchor_cov_m2[3 * a + 2, 3 * a + 2] += extra


def with_tag_heights(data: RangeData, survey: Survey | None, height_m: float,
                     std_m: float) -> Survey:
    """The survey plus a height-only row (z = ``height_m`` +- ``std_m``) for every tag stop
    of ``data`` that has no survey row of its own."""
    if survey is None:
        raise InputError("a tag height needs a survey: without one the frame (and so the "
                         "floor) is not known")
    if not (np.isfinite(height_m) and np.isfinite(std_m) and std_m > 0):
        raise InputError(f"tag height {height_m} m +- {std_m} m: the height must be a number "
                         "and its std positive")
    have = set(survey.ids)
    tags = [d for d, t in zip(data.device_ids, data.is_tag) if t and d not in have]
    if not tags:
        return survey
    xyz = np.vstack([survey.xyz_m, np.tile([np.nan, np.nan, height_m], (len(tags), 1))])
    std = np.r_[survey.std_m, np.full(len(tags), std_m)]
    lines = None if survey.lines is None else np.r_[survey.lines, np.zeros(len(tags), int)]
    return Survey.from_rows(list(survey.ids) + tags, xyz, std, source=survey.source,
                            lines=lines)


def tag_normal_var(model: nls.Model, done, is_tag: np.ndarray) -> np.ndarray:
    """Variance [m^2] of every tag stop's position along the tags' best-fit normal, from the
    cleaned fit's covariance (tags are the eliminated 3 x 3 blocks)."""
    from app.core.topology.result import marginals

    marg = marginals(model, done)[is_tag]
    nrm = geo.fit_plane(done.fit.x[is_tag]).normal
    return np.einsum("i,kij,j->k", nrm, marg, nrm)
