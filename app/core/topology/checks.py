"""Checks around the topology solve: what can be located, whether the survey can align it,
and the warnings a technician understands (mirror risk, sigma mismatch, split graph)."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from app.core.topology import geometry as geo
from app.core.topology import nls
from app.core.topology.data import Pairs, RangeData, Survey, pair_table
from app.errors import CalibrationError, InputError

log = logging.getLogger(__name__)

#: Devices need ranges to at least this many others to be located.
MIN_PARTNERS = 3
#: Survey planes flatter than this RMS [m] get the mirror check.
MIRROR_CHECK_RMS_M = 0.5


@dataclass(eq=False)
class Prepared:
    """The located part of the problem, re-indexed (n devices).

    data, pairs : ranges restricted to located devices. ids, is_tag, eliminate (tags without
    tag-tag ranges), surveyed (any coordinate). survey_xyz (n, 3) surveyed values or NaN.
    sv_dev, sv_coord, sv_value, sv_sigma, sv_row : one entry per surveyed coordinate.
    full_survey_dev : indices of devices with x, y and z surveyed. unlocated : ids left out.
    """

    data: RangeData
    pairs: Pairs
    n: int
    ids: tuple[str, ...]
    is_tag: np.ndarray
    eliminate: np.ndarray
    surveyed: np.ndarray
    survey_xyz: np.ndarray
    sv_dev: np.ndarray
    sv_coord: np.ndarray
    sv_value: np.ndarray
    sv_sigma: np.ndarray
    sv_row: np.ndarray
    full_survey_dev: np.ndarray
    survey: Survey | None
    warnings: list
    unlocated: tuple
    max_range_m: float
    links: object = None      # app.core.topology.links.Links, set by the solve


def _names(ids, idx, limit: int = 8) -> str:
    names = [ids[k] for k in idx]
    return ", ".join(names[:limit]) + (f" and {len(names) - limit} more" if len(names) > limit else "")


def prepare(data: RangeData, survey: Survey | None, sigma_ga_m: float) -> Prepared:
    """Check the inputs and decide which devices can be located (see module docstring)."""
    if not (np.isfinite(sigma_ga_m) and sigma_ga_m > 0):
        raise InputError(f"sigma_GA must be a positive distance in metres, not {sigma_ga_m}")
    n0 = data.n_devices
    ids0 = data.device_ids
    sv_xyz0 = np.full((n0, 3), np.nan)
    sv_std0 = np.full(n0, np.nan)
    sv_row0 = np.full(n0, -1)
    if survey is not None:
        for r, d in enumerate(survey.ids):
            if d not in ids0:
                raise InputError(f"{survey.where(r)}, column 'id': {d!r} does not appear in "
                                 f"{data.source} (ids are case-sensitive)")
            k = ids0.index(d)
            sv_xyz0[k], sv_std0[k], sv_row0[k] = survey.xyz_m[r], survey.std_m[r], r
    full0 = np.all(np.isfinite(sv_xyz0), axis=1)
    pairs0 = pair_table(data)
    warnings: list[str] = []
    keep = np.ones(n0, dtype=bool)
    pk = np.ones(pairs0.size, dtype=bool)
    while True:
        deg = np.bincount(np.r_[pairs0.i[pk], pairs0.j[pk]], minlength=n0)
        drop = keep & ~full0 & (deg < MIN_PARTNERS)
        if not drop.any():
            break
        for k in np.flatnonzero(drop):
            partners = sorted({ids0[o] for a, b in zip(pairs0.i[pk], pairs0.j[pk])
                               for o in ((b,) if a == k else (a,) if b == k else ())})
            if not partners:
                warnings.append(f"{ids0[k]}: no ranges to devices that can be located, so it "
                                "was left out")
                continue
            warnings.append(f"{ids0[k]}: ranges to only {len(partners)} device"
                            f"{'' if len(partners) == 1 else 's'} ({', '.join(partners)}); its "
                            "position cannot be determined, so it was left out")
        keep &= ~drop
        pk &= keep[pairs0.i] & keep[pairs0.j]
    kept = np.flatnonzero(keep)
    if kept.size == 0:
        raise CalibrationError(f"{data.source}: no device has ranges to 3 or more others")
    pos = np.full(n0, -1)
    pos[kept] = np.arange(kept.size)
    g = sp.coo_matrix((np.ones(int(pk.sum())), (pos[pairs0.i[pk]], pos[pairs0.j[pk]])),
                      shape=(kept.size, kept.size))
    ncomp, label = connected_components(g, directed=False)
    if ncomp > 1:
        sizes = np.bincount(label)
        fulls = np.bincount(label, weights=full0[kept].astype(float))
        main = int(np.lexsort((sizes, fulls))[-1])
        for c in range(ncomp):
            if c != main:
                members = kept[label == c]
                warnings.append(f"the ranging graph is split: {_names(ids0, members)} "
                                "have no ranges linking them to the other devices, so they "
                                "were left out (record ranges between the groups)")
        keep[kept[label != main]] = False
        pk &= keep[pairs0.i] & keep[pairs0.j]
        kept = np.flatnonzero(keep)
    unlocated = tuple(ids0[k] for k in np.flatnonzero(~keep))
    deg = np.bincount(np.r_[pairs0.i[pk], pairs0.j[pk]], minlength=n0)
    for k in kept:
        if deg[k] == MIN_PARTNERS and not full0[k]:
            warnings.append(f"{ids0[k]}: ranges to only 3 devices; located, but none of its "
                            "ranges can be checked for outliers (range it to a fourth device)")
    rows = keep[data.from_index] & keep[data.to_index]
    pos = np.full(n0, -1)
    pos[kept] = np.arange(kept.size)
    sub = RangeData(device_ids=tuple(ids0[k] for k in kept), is_tag=data.is_tag[kept],
                    from_index=pos[data.from_index[rows]], to_index=pos[data.to_index[rows]],
                    range_m=data.range_m[rows], std_m=data.std_m[rows],
                    rssi_dbm=data.rssi_dbm[rows], source=data.source,
                    lines=None if data.lines is None else data.lines[rows])
    pairs = pair_table(sub)
    n = kept.size
    is_tag = sub.is_tag.copy()
    if (~is_tag).sum() < 3:
        raise CalibrationError(f"{data.source}: only {(~is_tag).sum()} anchor(s) can be "
                               "located; at least 3 are needed")
    tt = is_tag[pairs.i] & is_tag[pairs.j]
    linked = np.zeros(n, dtype=bool)
    linked[pairs.i[tt]] = linked[pairs.j[tt]] = True
    eliminate = is_tag & ~linked
    sv_xyz = sv_xyz0[kept]
    sv_std = np.where(np.isnan(sv_std0[kept]), sigma_ga_m, sv_std0[kept])
    dev, coord = np.nonzero(np.isfinite(sv_xyz))
    full = np.flatnonzero(np.all(np.isfinite(sv_xyz), axis=1))
    if survey is not None:
        _check_survey(survey, [sub.device_ids[k] for k in full], sv_xyz[full])
    return Prepared(
        data=sub, pairs=pairs, n=n, ids=sub.device_ids, is_tag=is_tag, eliminate=eliminate,
        surveyed=np.any(np.isfinite(sv_xyz), axis=1), survey_xyz=sv_xyz, sv_dev=dev,
        sv_coord=coord, sv_value=sv_xyz[dev, coord], sv_sigma=sv_std[dev],
        sv_row=sv_row0[kept][dev], full_survey_dev=full, survey=survey, warnings=warnings,
        unlocated=unlocated, max_range_m=float(sub.range_m.max()))


def _check_survey(survey: Survey, ids: list[str], xyz: np.ndarray) -> None:
    if len(ids) < 4:
        have = f" ({', '.join(ids)})" if ids else ""
        raise InputError(f"{survey.source}: {len(ids)} located device{'' if len(ids) == 1 else 's'}"
                         f" with x, y and z surveyed{have}; geometric alignment needs at least "
                         "4 (or leave out the survey for a relative result)")
    plane = geo.fit_plane(xyz)
    if plane.spread_m[1] < max(0.05, 0.02 * plane.spread_m[0]):
        raise InputError(f"{survey.source}: the surveyed devices {', '.join(ids)} lie on one "
                         f"line (within {plane.spread_m[1]:.2f} m): they cannot fix the rotation "
                         "about that line; survey at least one device away from it")


def survey_plane(prep: Prepared) -> geo.Plane:
    return geo.fit_plane(prep.survey_xyz[prep.full_survey_dev])


def mirror_check(model: nls.Model, done, prep: Prepared,
                 threshold: float) -> tuple[list[str], float, nls.Fit | None]:
    """Delta-chi2 of the mirror image across the surveyed devices' plane (NaN if not run),
    the warning when it is small, and the mirrored fit."""
    plane = survey_plane(prep)
    if plane.rms_m >= MIRROR_CHECK_RMS_M:
        return [], float("nan"), None
    fit = done.fit
    mirrored = nls.solve(model, plane.reflect(fit.x), fit.offset_m, active=done.active,
                         xtol_m=1e-4, ftol=1e-8)
    delta = float(mirrored.cost - fit.cost)
    if delta >= threshold:
        return [], delta, mirrored
    names = _names(prep.ids, prep.full_survey_dev)
    how = "almost as well" if delta >= 0 else "better"
    tags = prep.is_tag
    side = "below"
    if tags.any() and np.median(fit.x[tags, 2]) > np.median(fit.x[~tags, 2]):
        side = "above (below would be under the floor)"
    return [f"the surveyed devices {names} are nearly coplanar (within {plane.rms_m:.2f} m): "
            f"the mirror image of the site across their plane fits the measurements {how} "
            f"(delta chi2 = {delta:.1f}); the solution with the tag stops {side} the "
            "anchors was kept. Survey one more device at a clearly different height to remove "
            "the ambiguity"], delta, mirrored


def _variance_factor_warning(f: float, prep: Prepared, sigma_m: float) -> str:
    """What a variance factor far from 1 means, against what the ranges were weighted with
    (one sigma_UWB, or each link's own std), and what to do."""
    own = prep.links is not None and bool(np.all(prep.links.own))
    what = "their stated uncertainties" if own else f"sigma_UWB = {sigma_m:.3f} m"
    ratio = np.sqrt(f)
    if f > 1:
        return (f"the ranges miss the fit {ratio:.1f} times more than {what} allows "
                f"(chi2 / dof = {f:.2f}): the predicted errors are too optimistic; look for "
                "biased links (NLOS, reflections) or give a larger sigma_UWB")
    better = "" if own else f"; a sigma_UWB of about {sigma_m * ratio:.3f} m fits them"
    return (f"the ranges fit {1 / ratio:.1f} times better than {what} assumes (chi2 / dof = "
            f"{f:.2f}): the predicted errors are pessimistic, not wrong{better}")


def sigma_warnings(prep: Prepared, done, model: nls.Model, sigma: float, estimated: bool) -> list[str]:
    """Range sigma consistency: the variance factor when sigma was given, correlated errors
    (pairs disagree far more than repeated rows scatter) when it was estimated."""
    out = []
    npair = model.n_pairs
    act = done.active
    dof = int(act.sum()) - model.layout()["dk"] - 3 * model.layout()["ne"]
    if not estimated and dof > 0:
        f = float(np.sum(done.lin.s[act] ** 2) / dof)
        own = prep.links is not None and bool(np.all(prep.links.own))
        # ranges better than their own stated std: the 3-sigma figures are conservative and
        # there is nothing to do, so nothing is said
        if f > 4.0 or (f < 0.25 and not own):
            out.append(_variance_factor_warning(f, prep, sigma))
    lk = prep.links
    k = float(np.median(prep.pairs.count))
    if estimated and lk is not None and lk.repeats and k >= 2 and lk.row_sigma_m > 0 \
            and sigma > 2.5 * lk.row_sigma_m / np.sqrt(k):
        out.append(f"repeated ranges of a link scatter by {lk.row_sigma_m:.3f} m, so a link "
                   f"of {k:.0f} rows should be good to {lk.row_sigma_m / np.sqrt(k):.3f} m, but "
                   f"the links miss the fit by {sigma:.3f} m: the errors are per-link biases "
                   "(multipath, antenna delays), not independent noise; each link counts as "
                   "one observation with sigma sqrt(row scatter^2 / rows + "
                   f"{sigma:.3f}^2), however many rows it has")
    return out


#: Warn when more than this share of the links is rejected.
MANY_REJECTED = 0.25


def rejection_warning(model: nls.Model, done, sigma_given: float | None) -> list[str]:
    """A warning with the likely cause when more than a quarter of the links is rejected."""
    npair = model.n_pairs
    rej = ~done.active[:npair]
    share = float(rej.mean()) if npair else 0.0
    if share <= MANY_REJECTED:
        return []
    e = (done.lin.s[:npair] * model.pair_sigma_m)[rej]
    head = (f"{int(rej.sum())} of {npair} links ({100 * share:.0f} %) were rejected as "
            "outliers: ")
    s_in = done.lin.s[:npair][~rej]
    scatter = float(np.sqrt(np.mean(s_in ** 2))) if s_in.size else float("nan")
    if sigma_given is not None and scatter > 1.5:
        cause = (f"even the links kept scatter {scatter:.1f} times more than the given "
                 f"sigma_UWB ({sigma_given:.3f} m) says, so it is too small for this site: "
                 "leave it out to estimate it")
    elif np.mean(e > 0) >= 0.8:
        cause = ("almost all are longer than the geometry allows, so the site is NLOS-heavy "
                 "(walls, racks, machines or people between the devices); the result rests "
                 "on the remaining links: add anchors with line of sight, or record the tag "
                 "stops where more anchors see them")
    else:
        cause = ("they are both too long and too short: check the survey (a typo moves the "
                 "whole site) and whether the devices' antenna delays are calibrated "
                 "(--range-offset)")
    return [head + cause]
