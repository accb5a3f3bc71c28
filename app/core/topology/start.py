"""Starting frames and the robust first pass of topology discovery.

The relative 3-2-1 frame without a survey, the tags-below bound, the soft-L1 then one-sided
Cauchy robust pass (NLOS excess path is never negative), the a-posteriori sigma hook used by
the rejection loop, and removing devices from the ranges.
"""

from __future__ import annotations

import numpy as np

from app.core.topology import covariance as cov
from app.core.topology import links
from app.core.topology import nls
from app.core.topology.data import RangeData
from app.core.topology.checks import Prepared

#: Link-to-link sigma b assumed for the first robust pass when it is to be estimated [m].
SIGMA_START_M = 0.1
#: The robust pass only has to land in the right basin; the refits converge fully.
_ROBUST_FTOL = 1e-7
_ROBUST_XTOL_M = 1e-4
#: The tags-below bound stays in the least-squares refits only this far from every tag [m].
BOUND_GAP_M = 0.3


def make_model(prep: Prepared, b_m: float, free: np.ndarray, offset: bool) -> nls.Model:
    """The least-squares model: one observation per link (``prep.links``) with sigma
    sqrt(a_p + b^2), ``b_m`` the link-to-link sigma."""
    lk = prep.links
    return nls.Model(
        n=prep.n, pair_p=prep.pairs.i, pair_q=prep.pairs.j, pair_r_m=lk.value_m.copy(),
        pair_sigma_m=lk.sigma(b_m), sv_dev=prep.sv_dev, sv_coord=prep.sv_coord,
        sv_value_m=prep.sv_value, sv_sigma_m=prep.sv_sigma, free=free,
        eliminate=prep.eliminate, offset=offset)


def set_sigma(model: nls.Model, prep: Prepared, b_m: float) -> None:
    """Set the link sigmas for link-to-link sigma ``b_m`` [m]."""
    model.pair_r_m = prep.links.value_m.copy()
    model.pair_sigma_m = prep.links.sigma(b_m)


def relative_frame(x: np.ndarray, prep: Prepared) -> tuple[np.ndarray, np.ndarray, str]:
    """3-2-1 frame: first anchor at the origin, the farthest anchor on +x, the anchor spanning
    the largest triangle with them in the xy plane (y > 0), tags below (z < 0)."""
    anchors = np.flatnonzero(~prep.is_tag)
    r1 = anchors[0]
    d = np.linalg.norm(x[anchors, :2] - x[r1, :2], axis=1)
    r2 = anchors[int(np.argmax(d))]
    ex = x[r2] - x[r1]
    ex /= np.linalg.norm(ex)
    area = np.linalg.norm(np.cross(x[anchors] - x[r1], ex), axis=1)
    r3 = anchors[int(np.argmax(area))]
    nz = np.cross(ex, x[r3] - x[r1])
    nz /= np.linalg.norm(nz)
    ey = np.cross(nz, ex)
    y = (x - x[r1]) @ np.vstack([ex, ey, nz]).T
    if prep.is_tag.any() and np.median(y[prep.is_tag, 2]) > 0:
        y[:, 2] = -y[:, 2]          # a mirror image is as valid as the original here
    free = np.ones((prep.n, 3), dtype=bool)
    free[r1] = False
    free[r2, 1:] = False
    free[r3, 2] = False
    ids = prep.ids
    text = (f"relative: {ids[r1]} at the origin, {ids[r2]} on the +x axis, {ids[r3]} in the "
            "xy plane (y > 0), tag stops below (z < 0); without a survey the site may also be "
            "the mirror image of this")
    return y, free, text


def z_max(x: np.ndarray, prep: Prepared) -> np.ndarray | None:
    """Tags-below bound: tag stops no higher than the lowest anchor (inactive at the truth
    when tags stand below ceiling anchors); None when the tags are not below."""
    anchors = ~prep.is_tag
    if not prep.is_tag.any() or np.median(x[prep.is_tag, 2]) >= np.median(x[anchors, 2]):
        return None
    zmax = np.full(prep.n, np.nan)
    zmax[prep.eliminate] = float(x[anchors, 2].min())
    return zmax


def tags_below(x: np.ndarray, prep: Prepared) -> int:
    anchors = ~prep.is_tag
    if not prep.is_tag.any():
        return 0
    return int(np.sum(x[prep.is_tag, 2] < np.median(x[anchors, 2])))


#: Tag stops more than this below the survey's z = 0 are taken to be under the floor [m].
FLOOR_M = -0.3


def plausible_side(x: np.ndarray, prep: Prepared) -> bool:
    """Whether the tag stops of ``x`` are on the plausible side of the anchors: below them
    (ceiling and wall mounts), unless that is under the floor of a survey whose z is height
    above the floor and the other side is not (anchors on the floor, tags carried above)."""
    if not prep.is_tag.any():
        return True
    anchors = ~prep.is_tag
    tz = np.median(x[prep.is_tag, 2])
    az = np.median(x[anchors, 2])
    if tz < az:
        return bool(tz >= FLOOR_M or 2 * az - tz < FLOOR_M)
    return bool(tz - 2 * (tz - az) < FLOOR_M)       # the mirror would be under the floor


#: Tag stops this far on both sides of the survey's plane make a folded site [m].
FOLD_M = 0.3


def folded(x: np.ndarray, prep: Prepared, plane) -> bool:
    """Whether the tag stops of ``x`` lie on both sides of the (flat) survey's ``plane``,
    some more than FOLD_M above it while most are below: with ceiling anchors that is a
    site folded across the plane, not a real layout."""
    if prep.is_tag.sum() < 3:
        return False
    h = plane.height(x[prep.is_tag])
    side = np.sign(np.median(h))
    if side == 0:
        return False
    return bool(np.any(side * h < -FOLD_M))


def flatten_tags(x: np.ndarray, prep: Prepared) -> np.ndarray:
    """A start with every tag stop at the median height of the tag stops of ``x``."""
    out = x.copy()
    if prep.is_tag.any():
        out[prep.is_tag, 2] = float(np.median(x[prep.is_tag, 2]))
    return out


def sigma_hook(prep: Prepared, state: dict):
    """Re-estimate the link-to-link sigma b (app.core.topology.links) from the active links.

    While outliers are still being tested (``final`` False) the test scale comes from the
    line-of-sight side of the residuals (the short ones: NLOS only lengthens a range, so the
    outliers still in the set do not inflate it), capped by the classical estimate. The final
    estimate (and the covariance) is the classical one of the inliers."""
    def hook(lin: cov.Linearised, c: cov.Covariance, active: np.ndarray,
             final: bool = True) -> bool:
        model = state["model"]
        npair = model.n_pairs
        use = active[:npair]
        if use.sum() < 2:
            return False
        e = (lin.s[:npair] * model.pair_sigma_m)[use]
        one_h = np.clip(1.0 - c.leverage[:npair][use], 1e-9, None)
        base = prep.links.base_var_m2[use]
        new = links.classical_b(e, base, one_h)
        if not np.isfinite(new):
            return False
        if not final and links.nlos_skewed(e, base, one_h):
            los = links.los_side_rms_b(e, base, one_h)
            if np.isfinite(los):
                # clearly inflated by the outliers still in the set: the LOS side; else at
                # most 1.25 times it (marginal residuals are often the smear of an outlier)
                new = 1.1 * los if new > 2.0 * los else min(new, 1.25 * los)
        elif not final:
            # symmetric residuals (a few gross outliers at most): at most 1.25 times the
            # two-sided robust scale, so the outliers still in the set do not mask one another
            new = min(new, 1.25 * links.two_sided_b(e, base, one_h))
        old = state["sigma"]
        state["sigma"] = new
        set_sigma(model, prep, new)
        return abs(new - old) > 1e-3 * max(old, 1e-3)
    return hook


#: Cauchy scales of the graduated redescending pass (in link sigmas), widest first.
GNC_SCALES = (8.0, 4.0, 2.0)


def _los_b(model: nls.Model, prep: Prepared, fit: nls.Fit) -> float:
    """Link sigma b from the line-of-sight side of the residuals at a robust fit
    (residuals are smaller than the errors by sqrt(1 - h), about 1 / 1.15 on average)."""
    npair = model.n_pairs
    lin = nls.linearise(model, fit.x, fit.offset_m)
    e = lin.s[:npair] * model.pair_sigma_m
    one_h = np.full(npair, 1.0 / 1.15 ** 2)
    b = links.los_side_b(e, prep.links.base_var_m2, one_h)
    if not np.isfinite(b):
        b = max(links.MAD_TO_SIGMA * float(np.median(np.abs(e))) * 1.15, 1e-4)
    return b


def robust(model: nls.Model, prep: Prepared, start: np.ndarray, sigma: float, est: bool,
            opts, should_stop) -> tuple[nls.Fit, float]:
    """Robust pass from ``start``: soft-L1 to reach the basin, then the graduated one-sided
    Cauchy pass of :func:`redescend`; with b to be estimated, b from the line-of-sight side
    of the residuals before and after the graduated pass. Returns the fit and its b."""
    set_sigma(model, prep, sigma)
    zmax = z_max(start, prep) if opts.tags_below else None
    fit = nls.solve(model, start, 0.0, loss="soft_l1", f_scale=2.0, z_max=zmax,
                    ftol=_ROBUST_FTOL, xtol_m=_ROBUST_XTOL_M, should_stop=should_stop)
    if not est:
        return redescend(model, fit, zmax, should_stop), sigma
    # b stays at its start value through the graduated pass: estimated at the soft-L1
    # estimate it would be inflated by the NLOS ranges that soft-L1 still follows
    fit = redescend(model, fit, zmax, should_stop)
    s_new = sigma
    for _ in range(3):
        b = _los_b(model, prep, fit)
        if abs(b - s_new) < 0.05 * s_new:
            break
        s_new = b
        set_sigma(model, prep, s_new)
        fit = redescend(model, fit, zmax, should_stop, scales=GNC_SCALES[-1:])
    return fit, s_new


def redescend(model: nls.Model, fit: nls.Fit, zmax, should_stop,
              scales: tuple = GNC_SCALES) -> nls.Fit:
    """Graduated one-sided Cauchy passes (scales ``scales``, widest first) from a soft-L1
    estimate: a redescending loss ignores gross NLOS ranges that soft-L1 still lets pull the
    weak coordinates (heights), and starting it wide keeps it in the basin; only ranges
    longer than the model get the robust loss (NLOS excess is never negative)."""
    for k, f in enumerate(scales):
        last = k == len(scales) - 1
        # the wide stages only have to carry the estimate into the next basin
        fit = nls.solve(model, fit.x, fit.offset_m, loss="cauchy", f_scale=f, z_max=zmax,
                        ftol=_ROBUST_FTOL if last else 1e-4,
                        xtol_m=_ROBUST_XTOL_M if last else 1e-3,
                        max_iter=100 if last else 25, nlos=True, should_stop=should_stop)
    return fit


def without(data: RangeData, drop: set[str]) -> RangeData:
    """The ranges without any row of the devices ``drop``."""
    keep = np.array([data.device_ids[f] not in drop and data.device_ids[t] not in drop
                     for f, t in zip(data.from_index, data.to_index)], dtype=bool)
    ids = data.device_ids
    sub = RangeData.from_rows([ids[k] for k in data.from_index[keep]],
                              [ids[k] for k in data.to_index[keep]], data.range_m[keep],
                              data.std_m[keep], data.rssi_dbm[keep], source=data.source,
                              lines=None if data.lines is None else data.lines[keep])
    # keep the caller's tag classification (the glob is not stored)
    tag_of = {d: bool(t) for d, t in zip(ids, data.is_tag)}
    return RangeData(device_ids=sub.device_ids,
                     is_tag=np.array([tag_of[d] for d in sub.device_ids], dtype=bool),
                     from_index=sub.from_index, to_index=sub.to_index, range_m=sub.range_m,
                     std_m=sub.std_m, rssi_dbm=sub.rssi_dbm, source=sub.source, lines=sub.lines)
