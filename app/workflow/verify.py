"""Verification points: the site's accuracy measured, not only predicted.

The technician tape-measures a few points on the floor (``id,x,y,z[,std_m]`` in metres),
puts the tag on each, and the commissioning locates it from its ranges to the anchors with
the anchors' own uncertainty (paper eq. 17, app.core.uncertainty.localize). Each point's horizontal
error against the tape (the quantity the map shows) is compared with the horizontal
3-sigma the commissioning predicts there for that measurement (eq. 17's covariance: the
anchors' uncertainty and the averaged ranges' sigma, plus the tape's own std): pass or
fail. The 3-D error and 3-sigma are listed too (heights are the least certain coordinate
when the anchors share a height); ``verification.csv`` lists every point.
The map's value at the point (eq. 18, one new range) is given alongside.
"""

from __future__ import annotations

import logging
import math
import re
import time
from dataclasses import dataclass
from typing import Callable, Mapping, Sequence

import numpy as np

from app.core.uncertainty import heatmap as hm
from app.core.site.acceptance import survey_units
from app.core.uncertainty.localize import localize_tag
from app.core.files.tables import Column, format_float, read_csv, write_csv
from app.errors import InputError
from app.workflow import ranges as rg
from app.workflow.collect import Collector, Exchanges

log = logging.getLogger(__name__)

POINT_COLUMNS = (Column("id", "str"), Column("x"), Column("y"), Column("z"),
                 Column("std_m", required=False, allow_empty=True))
#: A tape-measured point's std [m] when the file gives none.
TAPE_STD_M = 0.005
#: Anchors a point needs ranges to, each with at least this many ranges.
MIN_ANCHORS = 4
MIN_RANGES = 10
#: A range whose normalised residual exceeds this is left out (NLOS), while 4 anchors remain;
#: the point then fails (its note names the anchor).
REJECT_SIGMA = 4.0
_ID = re.compile(r"^[A-Za-z0-9_.-]{1,32}$")
CSV_COLUMNS = ("id", "x", "y", "z", "measured_x", "measured_y", "measured_z", "error_h_m",
               "error_3d_m", "sigma3_h_m", "sigma3_3d_m", "map_sigma3_m", "anchors", "pass")


@dataclass(frozen=True, eq=False)
class Points:
    """Tape-measured points: ids, xyz_m (k, 3) [m], std_m (k,) [m], source, lines."""

    ids: tuple[str, ...]
    xyz_m: np.ndarray
    std_m: np.ndarray
    source: str = "<points>"
    lines: tuple[int, ...] = ()


def read_points(path) -> Points:
    """Read ``id,x,y,z[,std_m]``; InputError naming file, row and column for a bad one."""
    t = read_csv(path, POINT_COLUMNS, what="verification points")
    ids = [str(v).strip() for v in t["id"]]
    xyz = np.column_stack([t["x"], t["y"], t["z"]]).astype(float)
    std = (np.asarray(t["std_m"], dtype=float) if "std_m" in t else np.full(len(ids), np.nan))
    seen: dict[str, int] = {}
    for i, d in enumerate(ids):
        if not _ID.match(d):
            raise InputError(f"{t.where(i, 'id')}: '{d}' is not a point id (letters, digits, "
                             "'.', '_' or '-', at most 32)")
        if d in seen:
            raise InputError(f"{t.where(i, 'id')}: '{d}' is also row {seen[d] + 1}")
        seen[d] = i
        for c, name in enumerate("xyz"):
            if not math.isfinite(xyz[i, c]):
                raise InputError(f"{t.where(i, name)}: not a finite number of metres")
        if math.isfinite(std[i]) and not 0 < std[i] <= 1.0:
            raise InputError(f"{t.where(i, 'std_m')}: {std[i]:g} m is not a tape std")
    unit = survey_units(xyz)
    if unit is not None:
        raise InputError(f"{t.where(0, 'x')}: {unit.message(ids)}")
    std = np.where(np.isfinite(std), std, TAPE_STD_M)
    return Points(tuple(ids), xyz, std, str(path), tuple(int(v) for v in t.lines))


def stop_name(tag: str, point_id: str) -> str:
    """The pseudo-device of the tag standing on a verification point."""
    return f"{tag}@v-{point_id}"


@dataclass(frozen=True)
class PointCheck:
    """One verification point: truth (tape), measured position, errors, prediction, verdict."""

    id: str
    truth_m: tuple[float, float, float]
    measured_m: tuple[float, float, float]
    error_h_m: float
    error_3d_m: float
    sigma3_h_m: float
    sigma3_3d_m: float
    map_sigma3_m: float
    anchors: int
    passed: bool
    note: str = ""


def point_ranges(ex: Exchanges, cals, shape, anchors: Sequence[str], tag: str,
                 points: Points) -> dict[str, dict[str, tuple[float, float, int]]]:
    """{point id: {anchor: (mean range [m], its std [m], count)}} from the exchanges."""
    names = {stop_name(tag, p): p for p in points.ids}
    # only the points' exchanges (the anchors keep ranging: the rest is most of the rows)
    ex = ex.subset(np.isin(ex.stop, [k for k, s in enumerate(ex.stops) if s in names]))
    data = rg.topology_ranges(ex, cals, shape, anchors, [tag])
    data, _ = rg.drop_moving_rows(data)
    ids = data.device_ids
    out: dict[str, dict[str, list[float]]] = {p: {} for p in points.ids}
    for i, j, r in zip(data.from_index, data.to_index, data.range_m):
        a, b = ids[i], ids[j]
        if b in names and a in anchors:
            out[names[b]].setdefault(a, []).append(float(r))
        elif a in names and b in anchors:
            out[names[a]].setdefault(b, []).append(float(r))
    res = {}
    for p, per in out.items():
        res[p] = {}
        for a, v in per.items():
            v = np.asarray(v)
            s = float(np.std(v, ddof=1)) if v.size > 1 else math.nan
            res[p][a] = (float(v.mean()), s, int(v.size))
    return res


def check_point(result, point_id: str, truth_m, tape_std_m: float,
                ranges: Mapping[str, tuple[float, float, int]], sigma_one_m: float,
                floor_m: float = rg.LINK_FLOOR_M) -> PointCheck:
    """Locate the tag on one point with eq. 17 and judge the error against its 3-sigma."""
    truth = np.asarray(truth_m, dtype=float)
    aid = list(result.anchor_ids)
    use = [(a, m, s, n) for a, (m, s, n) in ranges.items() if a in aid and n >= MIN_RANGES // 2]
    nan3 = (math.nan,) * 3
    if len(use) < MIN_ANCHORS:
        return PointCheck(point_id, tuple(truth), nan3, math.nan, math.nan, math.nan, math.nan,
                          math.nan, len(use), False,
                          f"ranges to {len(use)} anchors; at least {MIN_ANCHORS} needed")
    anchors_m = np.array([result.position(a) for a in aid])
    # one sigma per point: the averaged ranges' scatter (sigma_one / sqrt n) and the floor
    sig = float(np.median([math.sqrt(sigma_one_m ** 2 / n + floor_m ** 2) for _, _, _, n in use]))
    keep = list(use)
    fix = None
    while True:
        idx = [aid.index(a) for a, *_ in keep]
        r = [m for _, m, _, _ in keep]
        start = None if fix is None else fix.position_m
        fix = localize_tag(idx, r, anchors_m, result.anchor_cov_m2, sig, method="full",
                           start_m=start)
        z = np.abs(fix.residuals_m) / sig
        if len(keep) <= MIN_ANCHORS or z.max() <= REJECT_SIGMA:
            break
        keep.pop(int(np.argmax(z)))  # NLOS to that anchor: leave it out, locate again
    cov = fix.covariance_m2 + tape_std_m ** 2 * np.eye(3)
    e = fix.position_m - truth
    lam_h = float(np.linalg.eigvalsh(0.5 * (cov[:2, :2] + cov[:2, :2].T)).max())
    s3h = 3.0 * math.sqrt(max(lam_h, 0.0))
    s3 = 3.0 * math.sqrt(max(float(np.linalg.eigvalsh(0.5 * (cov + cov.T)).max()), 0.0))
    eh, e3 = float(np.hypot(e[0], e[1])), float(np.linalg.norm(e))
    mapped, _ = hm.localization_sigma3(anchors_m, result.anchor_cov_m2, sigma_one_m,
                                       truth[None, :])
    dropped = sorted({a for a, *_ in use} - {a for a, *_ in keep})
    note = "" if not dropped else (f"the range to {', '.join(dropped)} contradicts the others "
                                   "(NLOS, or the anchor is not where the result says)")
    # a point that needed a range left out is not a pass, however small its error
    return PointCheck(point_id, tuple(truth), tuple(float(v) for v in fix.position_m), eh, e3,
                      s3h, s3, float(np.ravel(mapped)[0]), len(keep),
                      bool(fix.success and eh <= s3h and not dropped), note)


def check_all(result, ex: Exchanges, cals, shape, anchors, tag: str, points: Points,
              sigma_one_m: float) -> list[PointCheck]:
    """Every point of ``points`` located from the exchanges ``ex``."""
    per = point_ranges(ex, cals, shape, anchors, tag, points)
    return [check_point(result, p, points.xyz_m[k], float(points.std_m[k]), per[p], sigma_one_m)
            for k, p in enumerate(points.ids)]


def point_has_data(ex: Exchanges, name: str, anchors, tag: str) -> bool:
    """The tag on point ``name`` has enough ranges to enough anchors to be located (the rule
    that ends a point after its dwell, in the wizard and the CLI; a gateway delivers late)."""
    anchors = list(anchors)
    if name not in ex.stops or tag not in ex.ids or not len(ex):
        return False
    here = ex.stop == ex.stops.index(name)  # one pass over the rows (the wizard asks often)
    ti = ex.ids.index(tag)
    a, b = ex.a[here], ex.b[here]
    other = np.where(a == ti, b, a)[(a == ti) | (b == ti)]
    counts = np.bincount(other, minlength=len(ex.ids))
    have = sum(1 for d in anchors if d in ex.ids and counts[ex.ids.index(d)] >= 2 * MIN_RANGES)
    return have >= min(len(anchors), MIN_ANCHORS)


def measure(sim, station, usb_ids, tag: str, anchors, points: Points, *, dwell_s: float,
            timeout_s: float, should_stop: Callable[[], bool], say=None) -> Exchanges:
    """The simulated technician puts the tag on every point; the exchanges recorded there."""
    col = type(station.collector)(usb_ids, [tag])  # a gateway's counts the relayed ranges
    station.set_collector(col)
    for k, (p, xyz) in enumerate(zip(points.ids, points.xyz_m)):
        if should_stop():
            raise KeyboardInterrupt
        if say is not None:
            say(k, p)
        sim.place_tag(tag, xyz)
        t0 = time.monotonic()
        name = stop_name(tag, p)
        col.begin_stop(name, t0)

        def done(name=name, t0=t0) -> bool:
            if time.monotonic() - t0 < dwell_s + col.settle_s:
                return False
            return point_has_data(col.snapshot(), name, anchors, tag)

        station.run_until(done, dwell_s + timeout_s, should_stop)
        col.end_stop(time.monotonic())
    return col.snapshot()


def run_points(points: Points, result, sim, station, session, anchors, tag: str, shape,
               sigma_one_m: float, *, dwell_s: float, timeout_s: float, say, stop) -> list[PointCheck]:
    """``uwbc commission --verify``: measure every point and check it; progress via ``say``."""
    ex = measure(sim, station, [d.id for d in session.devices], tag, anchors, points,
                 dwell_s=dwell_s, timeout_s=timeout_s, should_stop=stop,
                 say=lambda k, p: say(0.93, f"verification: tag {tag} on point {p} "
                                            f"({k + 1} of {len(points.ids)})"))
    checks = check_all(result, ex, session.calibrations, shape, anchors, tag, points, sigma_one_m)
    for c in checks:
        say(-1, f"{c.id:<8} error {c.error_h_m:.3f} m horizontal, {c.error_3d_m:.3f} m 3-D; "
                f"predicted 3-sigma {c.sigma3_h_m:.3f} / {c.sigma3_3d_m:.3f} m: "
                f"{'pass' if c.passed else 'FAIL'} {c.note}".rstrip())
    say(0.95, summary(checks))
    return checks


def summary(checks: Sequence[PointCheck]) -> str:
    """``n of k points within their predicted 3-sigma`` and the worst error."""
    ok = sum(c.passed for c in checks)
    worst = max((c.error_h_m for c in checks if math.isfinite(c.error_h_m)), default=math.nan)
    failed = [c.id for c in checks if not c.passed]
    return (f"verification: {ok} of {len(checks)} points within their predicted 3-sigma "
            f"(largest horizontal error {worst:.3f} m)"
            + (f"; outside: {', '.join(failed)}" if failed else ""))


def write_csv_file(path, checks: Sequence[PointCheck]) -> None:
    """``verification.csv``: one row per point (CSV_COLUMNS)."""
    rows = []
    for c in checks:
        rows.append([c.id, *(format_float(v, 4) for v in c.truth_m),
                     *(format_float(v, 4) for v in c.measured_m),
                     *(format_float(v, 4) for v in (c.error_h_m, c.error_3d_m, c.sigma3_h_m,
                                                    c.sigma3_3d_m, c.map_sigma3_m)),
                     str(c.anchors), "pass" if c.passed else "fail"])
    write_csv(path, list(CSV_COLUMNS), rows)
