"""Topology discovery with geometric alignment: the robust pipeline of paper Section III-B/C.

solve_topology(ranges, survey, options) runs: checks (devices with too few ranges, a split
ranging graph, the survey's usability), a mirror-safe start (app.core.topology.initialise), the
alignment to the survey trying both chiralities, a robust soft-L1 pass with tags kept below
the anchors, the rejection loop of app.core.topology.outliers, sigma_UWB a posteriori, a re-solve of a
site folded across a flat survey's plane, on NLOS-heavy sites the one-sided Cauchy pass and
sandwich covariance of app.core.topology.robust_cov, else the Laplace covariance (inverse Hessian,
tags eliminated first), and the warnings a technician needs.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from app.core.topology import offsets as device_offsets
from app.core.topology import geometry as geo
from app.core.topology import links
from app.core.topology import nls
from app.core.topology import outliers
from app.core.topology import robust_cov
from app.core.topology import heights
from app.core.topology import start as ts
from app.core.topology.initialise import relative_positions
from app.core.topology.data import RangeData, Survey, canonical
from app.core.topology.checks import (MIRROR_CHECK_RMS_M, Prepared, mirror_check, prepare,
                                      rejection_warning, sigma_warnings)
# the result types live beside the code that assembles them; imported from here too
from app.core.topology.result import Outlier, TopologyResult, assemble  # noqa: F401

log = logging.getLogger(__name__)



@dataclass(frozen=True)
class SolveOptions:
    """Options of :func:`solve_topology`.

    sigma_uwb_m : range sigma [m] for rows without std_m; None estimates it a posteriori.
    sigma_ga_m : survey sigma [m] for survey rows without std_m (eq. 16's sigma_GA).
    range_offset : also estimate one common range offset [m] (uncalibrated delays).
    device_offsets : one range offset per device instead (app.core.topology.offsets).
    reject_sigma, readmit_sigma : thresholds of the normalised-residual test.
    min_ranges : a device keeps at least this many ranges.
    tags_below : keep tag stops below the anchors during the robust pass and prefer, among
        mirror images that fit alike, the one with tags below.
    mirror_delta_chi2 : warn when the mirrored solution is worse by less than this.
    tag_height_m, tag_height_std_m : the height of every tag stop in the survey frame (a
        tripod), a soft height row of that std for each stop without its own survey row;
        the tags-below bound and preference are then not needed and are off.
    """

    sigma_uwb_m: float | None = None
    sigma_ga_m: float = 0.01
    range_offset: bool = False
    reject_sigma: float = 3.0
    readmit_sigma: float = 2.5
    min_ranges: int = 4
    tags_below: bool = True
    mirror_delta_chi2: float = 50.0
    tag_height_m: float | None = None
    tag_height_std_m: float = 0.05
    device_offsets: bool = False

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def _progress(progress, fraction: float, text: str) -> None:
    if progress is not None:
        progress(float(fraction), text)


def solve_topology(data: RangeData, survey: Survey | None = None,
                   options: SolveOptions | None = None,
                   progress: Callable[[float, str], None] | None = None,
                   should_stop: Callable[[], bool] | None = None, *, _depth: int = 0,
                   _carry: tuple = ((), ()), _flat_tags: bool = False,
                   _out: dict | None = None) -> TopologyResult:
    """Anchor and tag-stop positions with covariance from ranges and an optional survey.

    Parameters
    ----------
    data : the ranges (anchor-to-anchor and anchor-to-tag; tags selected by id pattern).
    survey : surveyed coordinates (>= 4 devices with x, y, z, not collinear) or None for a
        relative result.
    options : see :class:`SolveOptions`.
    progress : called with (fraction 0..1, text). should_stop : polled; True ends early
        with ``success`` False.

    Raises InputError (bad survey, unknown ids) and CalibrationError (geometry that cannot
    be solved); a fit that does not converge is returned with ``success`` False.
    """
    opts = options or SolveOptions()
    if opts.device_offsets and not _depth:
        return device_offsets.solve(data, survey, opts, progress, should_stop,
                                    solve_topology=solve_topology)
    _progress(progress, 0.0, "checking the measurements")
    if not _depth:
        data = canonical(data)      # any row order and link direction: the same result
    if opts.tag_height_m is not None:
        survey = heights.with_tag_heights(data, survey, opts.tag_height_m, opts.tag_height_std_m)
        opts = replace(opts, tags_below=False)
    prep = prepare(data, survey, opts.sigma_ga_m)
    warnings = list(_carry[0]) + list(prep.warnings)
    if _carry[1]:
        prep.unlocated = tuple(prep.unlocated) + tuple(_carry[1])
    prep.links = links.build(prep.data, prep.pairs, opts.sigma_uwb_m)
    # b (the link-to-link sigma) is estimated unless sigma_UWB is given and every link has a
    # single row: then the given sigma is the whole link sigma
    est = opts.sigma_uwb_m is None or prep.links.repeats
    sigma = ts.SIGMA_START_M if est else 0.0
    _progress(progress, 0.1, "starting positions")
    x0 = relative_positions(prep.n, prep.pairs.i, prep.pairs.j, prep.pairs.median_m,
                            prep.is_tag)
    flat = False
    if survey is None:
        start, free, frame = ts.relative_frame(x0, prep)
    else:
        free = np.ones((prep.n, 3), dtype=bool)
        frame = "survey: coordinates of the surveyed devices (geometric alignment, eq. 16)"
        full = prep.full_survey_dev
        plane = geo.fit_plane(prep.survey_xyz[full])
        flat = plane.rms_m < MIRROR_CHECK_RMS_M
        rot, t = geo.kabsch(x0[full], prep.survey_xyz[full])
        start = x0 @ rot.T + t
        if flat and opts.tags_below and not ts.plausible_side(start, prep):
            # A flat survey aligns the start of either chirality equally well; the wrong
            # one puts the tag stops above the ceiling (or under the floor): its mirror.
            start = plane.reflect(start)
        if _flat_tags:
            start = ts.flatten_tags(start, prep)
    model = ts.make_model(prep, sigma, free, opts.range_offset)
    state = {"model": model, "sigma": sigma}
    _progress(progress, 0.2, "robust first pass")
    fits = [ts.robust(model, prep, start, sigma, est, opts, should_stop)]
    if survey is not None and not flat:
        # a survey with height: the other chirality is a separate, usually much worse fit
        rot, t = geo.kabsch(x0[full], prep.survey_xyz[full], reflect=True)
        _progress(progress, 0.4, "robust first pass, mirror image")
        fits.append(ts.robust(model, prep, x0 @ rot.T + t, sigma, est, opts, should_stop))
    best = 0
    if len(fits) == 2:
        ts.set_sigma(model, prep, min(f[1] for f in fits))
        c0, c1 = (float(nls.robust_cost(model, f.x, f.offset_m, 2.0)) for f, _ in fits)
        if abs(c0 - c1) < opts.mirror_delta_chi2 and opts.tags_below:
            below = [ts.tags_below(f.x, prep) for f, _ in fits]
            best = int(np.argmax(below)) if below[0] != below[1] else int(c1 < c0)
        else:
            best = int(c1 < c0)
    fit, sigma = fits[best]
    if should_stop is not None and should_stop():
        return _stopped(prep, warnings)
    guard = outliers.Guard(model, opts.min_ranges,
                           prep.survey_xyz if survey is not None else None)
    settings = outliers.TestSettings(reject=opts.reject_sigma, readmit=opts.readmit_sigma,
                                     min_ranges=opts.min_ranges)
    if not _depth:
        bad = outliers.unverifiable_stops(model, fit.x, fit.offset_m, guard, settings)
        if bad:
            notes, drop = _unverifiable_notes(bad, model, fit, prep, guard)
            return solve_topology(ts.without(data, drop), survey, options, progress,
                                  should_stop, _depth=1, _carry=(notes, tuple(sorted(drop))))
    _progress(progress, 0.6, "testing ranges for outliers")
    done = _clean(model, prep, fit, sigma, est, state, guard, settings, opts, should_stop)
    if opts.tags_below:
        done = _unflip_anchors(model, prep, done, est, state, guard, settings, opts, should_stop)
    done = _choose_sides(model, prep, done, est, state, guard, settings, opts, should_stop)
    if should_stop is not None and should_stop():
        return _stopped(prep, warnings)
    _progress(progress, 0.9, "covariance and checks")
    delta = float("nan")
    if survey is not None:
        more, delta, mirrored = mirror_check(model, done, prep, opts.mirror_delta_chi2)
        implausible = (flat and opts.tags_below and mirrored is not None
                       and delta < opts.mirror_delta_chi2
                       and not ts.plausible_side(done.fit.x, prep)
                       and ts.plausible_side(mirrored.x, prep))
        if flat and mirrored is not None and (delta < -opts.mirror_delta_chi2 or implausible):
            # the data clearly prefer the mirror image, or fit both alike and only the
            # mirror has the tag stops on the plausible side (a re-solve, e.g. of the
            # anchors' sides, can carry the whole site across the survey's plane)
            again = ts.redescend(model, mirrored, None, should_stop)
            done = _clean(model, prep, again, state["sigma"], est, state, guard, settings,
                          opts, should_stop)
            more, delta, _ = mirror_check(model, done, prep, opts.mirror_delta_chi2)
        warnings += more
    if flat and opts.tags_below and not _flat_tags and ts.folded(done.fit.x, prep, plane):
        # some tag stops ended above the surveyed anchors' plane, the others below: the site
        # folded across it (a start whose tag heights NLOS ranges scattered, pinned to the
        # tags-below bound); solve again from the start with the tags at one height
        other = {}
        again = solve_topology(data, survey, options, None, should_stop, _depth=_depth,
                               _carry=_carry, _flat_tags=True, _out=other)
        if _unfolds(model, prep, done, state["sigma"], other, plane, opts.mirror_delta_chi2):
            log.info("the site folded across the survey's plane: the solve from tag stops at "
                     "one height fits all ranges better")
            if _out is not None:
                _out.update(other)
            return again
        ts.set_sigma(model, prep, state["sigma"])
    if est:
        done = robust_cov.downweight_long(model, done, should_stop)
    sigma = state["sigma"]
    # the given sigma when it is the whole link sigma (b = 0 then), else the estimate
    warnings += sigma_warnings(prep, done, model, sigma if est else opts.sigma_uwb_m, est)
    warnings += rejection_warning(model, done, opts.sigma_uwb_m)
    amb = heights.ambiguous_anchors(model, done.fit.x, done.fit.offset_m, heights.z_free(prep),
                                    prep.is_tag, done.active, AMBIGUOUS_DELTA_CHI2,
                                    heights.tag_normal_var(model, done, prep.is_tag))
    warnings += heights.ambiguity_notes(prep, done, amb)
    # the sandwich where the link model is known to be incomplete: an NLOS-heavy site, whose
    # inliers went through the one-sided Cauchy pass (done.weight set)
    widened = (robust_cov.sandwich(model, done.lin, done.cov, done.active, done.weight)
               if est and done.weight is not None else None)
    if widened is not None:
        done.cov = widened
    result = assemble(prep, model, done, sigma, est, warnings, frame, survey is None, opts, delta)
    heights.widen(result, prep, done, amb)
    if _out is not None:
        _out.update(prep=prep, model=model, done=done, sigma=sigma)
    _progress(progress, 1.0, "done")
    return result


def _unfolds(model, prep, done, b_m: float, other: dict, plane, margin: float) -> bool:
    """Whether the solve in ``other`` (from tag stops at one height) is unfolded and fits
    all ranges about as well as ``done`` or better: its NLOS-aware robust cost at a common
    link sigma is not higher by ``margin`` (as for the mirror image: where the data fit
    both alike, the plausible layout wins)."""
    if "done" not in other or other["prep"].ids != prep.ids or other["prep"].n != prep.n:
        return False
    x1 = other["done"].fit.x
    if ts.folded(x1, prep, plane):
        return False
    ts.set_sigma(model, prep, max(b_m, other["sigma"]))
    c0 = heights.nlos_cost(model, done.fit.x, done.fit.offset_m)
    c1 = heights.nlos_cost(model, x1, other["done"].fit.offset_m)
    log.debug("fold check: robust cost %.1f (folded) -> %.1f", c0, c1)
    return bool(c1 < c0 + margin)


def _clean(model, prep, fit, sigma, est, state, guard, settings, opts, should_stop):
    """The rejection loop from the robust ``fit`` (tags-below bound where it is inactive)."""
    zmax = ts.z_max(fit.x, prep) if opts.tags_below else None
    if zmax is not None and prep.eliminate.any():
        # In the refits the bound only guards against a tag flipping above the ceiling; where
        # tags stand nearly in the anchors' plane it would be active and stall the fit.
        gap = float(np.nanmin(zmax) - fit.x[prep.eliminate, 2].max())
        if gap < ts.BOUND_GAP_M:
            zmax = None
    state["sigma"] = sigma
    ts.set_sigma(model, prep, sigma)
    return outliers.clean(model, fit.x, fit.offset_m, guard, settings,
                          sigma_hook=ts.sigma_hook(prep, state) if est else None,
                          should_stop=should_stop, z_max=zmax)


#: A free anchor whose mirror image across the tags' plane fits its inliers within this
#: delta chi2 is reported as height-ambiguous.
AMBIGUOUS_DELTA_CHI2 = 9.0


def _choose_sides(model, prep, done, est, state, guard, settings, opts, should_stop):
    """With the tag stops at one height, choose jointly on which side of the tags' plane
    every free anchor goes (topology_heights.choose_sides), clean again from there, and
    keep the solution with the lower NLOS-aware robust cost of all ranges."""
    flips = heights.choose_sides(model, done.fit.x, done.fit.offset_m, heights.z_free(prep),
                                 prep.is_tag, heights.tag_normal_var(model, done, prep.is_tag))
    if not flips:
        return done
    start = done.fit.x.copy()
    for k, there in flips:
        start[k] = there
    again = nls.solve(model, start, done.fit.offset_m, loss="cauchy", f_scale=2.0,
                      nlos=True, should_stop=should_stop)
    b_now = state["sigma"]
    other = _clean(model, prep, again, b_now, est, state, guard, settings, opts, should_stop)
    b_other = state["sigma"]
    ts.set_sigma(model, prep, max(b_now, b_other))
    c0 = heights.nlos_cost(model, done.fit.x, done.fit.offset_m)
    c1 = heights.nlos_cost(model, other.fit.x, other.fit.offset_m)
    log.debug("sides %s: robust cost %.1f -> %.1f", [prep.ids[k] for k, _ in flips], c0, c1)
    keep_other = c1 < c0 and (not opts.tags_below or ts.plausible_side(other.fit.x, prep)
                              or not ts.plausible_side(done.fit.x, prep))
    state["sigma"] = b_other if keep_other else b_now
    ts.set_sigma(model, prep, state["sigma"])
    return other if keep_other else done


def _unflip_anchors(model, prep, done, est, state, guard, settings, opts, should_stop):
    """A free anchor that ended below the tag stops, in a site whose anchors are above them,
    has most likely taken the mirror image of its position across the tags' plane (its
    ranges to the tags fit alike there; a few NLOS anchor-to-anchor links are enough to tip
    it). Reflect such anchors back, clean again, and keep whichever fits all ranges better."""
    x = done.fit.x
    tags = prep.is_tag
    if tags.sum() < 3:
        return done
    free = ~tags.copy()
    free[prep.full_survey_dev] = False
    top = float(x[tags, 2].max())
    if np.median(x[~tags, 2]) <= top:
        return done  # anchors not mounted above the tags: no side to prefer
    low = np.flatnonzero(free & (x[:, 2] < top))
    if not low.size:
        return done
    plane = geo.fit_plane(x[tags])
    start = x.copy()
    start[low] = plane.reflect(x[low])
    if np.any(start[low, 2] <= top):
        return done
    again = nls.solve(model, start, done.fit.offset_m, loss="cauchy", f_scale=2.0, nlos=True,
                      should_stop=should_stop)
    other = _clean(model, prep, again, state["sigma"], est, state, guard, settings, opts,
                   should_stop)
    # the solution that explains more ranges wins (a soft cost would favour the one that
    # absorbs the NLOS links); equal counts: the smaller least-squares cost
    n_now, n_other = int(done.active.sum()), int(other.active.sum())
    log.debug("unflip %s: %d -> %d inliers, cost %.1f -> %.1f", [prep.ids[k] for k in low],
              n_now, n_other, done.fit.cost, other.fit.cost)
    if n_other > n_now or (n_other == n_now and other.fit.cost < done.fit.cost):
        log.info("anchors %s were below the tag stops: their reflection fits better",
                 ", ".join(prep.ids[k] for k in low))
        return other
    return done


def _unverifiable_notes(bad, model, fit, prep, guard) -> tuple[list[str], set[str]]:
    notes = []
    n_r = guard.counts(np.ones(model.n_obs, dtype=bool))
    for d, (k, w) in bad.items():
        other = model.pair_q[k] if model.pair_p[k] == d else model.pair_p[k]
        e = model.pair_r_m[k] - np.linalg.norm(fit.x[d] - fit.x[other]) - fit.offset_m
        notes.append(f"{prep.ids[d]}: its range to {prep.ids[other]} misses the others by "
                     f"{e:+.2f} m ({abs(w):.0f} sigma), but with only {int(n_r[d])} ranges it "
                     f"cannot be checked, so {prep.ids[d]} was left out (range it to more "
                     "anchors)")
    return notes, {prep.ids[d] for d in bad}


def _stopped(prep: Prepared, warnings: list[str]) -> TopologyResult:
    n = prep.n
    return TopologyResult(
        ids=prep.ids, roles=tuple("tag" if t else "anchor" for t in prep.is_tag),
        surveyed=tuple(bool(s) for s in prep.surveyed), positions_m=np.full((n, 3), np.nan),
        marginals_m2=np.full((n, 3, 3), np.nan), anchor_ids=(), anchor_cov_m2=np.zeros((0, 0)),
        outliers=(), sigma_uwb_m=float("nan"), sigma_estimated=False, warnings=tuple(warnings),
        relative=False, frame="", success=False, message="stopped before the end")
