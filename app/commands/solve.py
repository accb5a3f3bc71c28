"""``uwbc solve``: topology discovery with geometric alignment (paper eq. 13-16)."""

from __future__ import annotations

import argparse
import logging
import math

from app.errors import InputError, QualityError

log = logging.getLogger(__name__)

#: ids matching this are tag stops (app.core.topology.data.DEFAULT_TAGS_GLOB; kept here so
#: that building the command line does not import numpy and the solver)
DEFAULT_TAGS_GLOB = "T*"


def positive_m(text: str) -> float:
    """argparse type: a positive finite distance in metres."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"{text!r} must be a positive distance in metres")
    return v


#: std of a tag height given without one [m] (a tripod measured with a tape).
TAG_HEIGHT_STD_M = 0.05


def tag_height(text: str) -> tuple[float, float]:
    """argparse type of ``--tag-height M[:STD]``: the tag stops' height [m] in the survey
    frame and its standard deviation [m] (default 0.05)."""
    head, _, tail = text.partition(":")
    try:
        h = float(head)
        std = float(tail) if tail else TAG_HEIGHT_STD_M
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected M or M:STD in metres, e.g. "
                                         "1.5 or 1.5:0.02") from None
    if not (math.isfinite(h) and math.isfinite(std) and std > 0):
        raise argparse.ArgumentTypeError(f"{text!r}: the height must be a number and its std "
                                         "a positive distance in metres")
    return h, std


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "solve", help="topology discovery with geometric alignment",
        description="Estimate anchor and tag-stop positions with their covariance from "
        "anchor-to-anchor and anchor-to-tag ranges (nonlinear least squares, paper eq. 14-16), "
        "reject NLOS outliers with redundancy-normalised residuals, and align to surveyed "
        "coordinates. Without --survey the result is relative (frame fixed by three anchors).",
        epilog="Ranges CSV: from,to,range_m[,std_m,rssi_dbm]; repeated rows of a pair are "
        "repeated measurements. Survey CSV: id,x,y,z[,std_m]; an empty cell means not "
        "measured (a row with only z is a height-only survey). Exit 0 ok, 1 quality check "
        "(--max-sigma3) failed, 2 bad input.")
    p.add_argument("ranges", metavar="RANGES.csv", help="ranges between devices")
    p.add_argument("--survey", metavar="SURVEY.csv",
                   help="surveyed coordinates; at least 4 devices with x, y and z, not on one "
                   "line (default: none, relative result)")
    p.add_argument("--sigma-uwb", type=positive_m, metavar="M",
                   help="standard deviation [m] of one range row about its link's value (the "
                   "repeat scatter) for rows without std_m; the per-link part is estimated "
                   "from the link-to-link scatter (when every link has one row, M is the "
                   "whole link sigma). Default: both estimated from the data")
    p.add_argument("--sigma-ga", type=positive_m, default=0.01, metavar="M",
                   help="survey standard deviation [m] of rows without std_m (default 0.01)")
    p.add_argument("--tags", default=DEFAULT_TAGS_GLOB, metavar="GLOB",
                   help=f"ids matching this pattern are tag stops, others anchors (default "
                   f"{DEFAULT_TAGS_GLOB!r})")
    p.add_argument("--range-offset", action="store_true",
                   help="also estimate one range offset [m] common to all ranges (devices "
                   "without hardware-delay calibration); reported in the result")
    p.add_argument("--device-offsets", action="store_true",
                   help="estimate one range offset [m] per device (uncalibrated antenna "
                   "delays; a tag stop T1@3 belongs to device T1) with the positions; "
                   "reported with their std, and the devices whose offset is not "
                   "identifiable one by one are named. Excludes --range-offset")
    p.add_argument("--store-offsets", action="store_true",
                   help="with --device-offsets: keep each identifiable device's offset o in "
                   "the calibration database as its hardware delay X = 2 o / c [ns] with the "
                   "std, method 'topology' (devices found by their id; a measured delay in "
                   "force stays in force, the estimate goes to the history)")
    p.add_argument("--db", metavar="PATH", help="calibration database of --store-offsets "
                   "(default: $UWBC_DB, else the user's data folder)")
    p.add_argument("--tag-height", type=tag_height, metavar="M[:STD]",
                   help="every tag stop stood at height M in the survey frame (a tripod), "
                   f"std STD (default {TAG_HEIGHT_STD_M} m): soft height rows for the stops "
                   "(needs --survey)")
    p.add_argument("--reject-sigma", type=positive_m, default=3.0, metavar="K",
                   help="reject a range whose normalised residual exceeds K (default 3.0)")
    p.add_argument("--max-sigma3", type=positive_m, metavar="M",
                   help="quality check: exit 1 when the worst 3-sigma error of a tag over the "
                   "covered floor (the uncertainty map, as `uwbc heatmap` draws it) exceeds M "
                   "metres, as in `uwbc commission` (the result is written anyway)")
    p.add_argument("-o", "--output", required=True, metavar="RESULT.json",
                   help="result file (JSON, see docs/system-calibration.md)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from app.core.topology.data import read_ranges, read_survey
    from app.core.topology.pipeline import SolveOptions, solve_topology
    from app.core.files.outputs import check_output
    from app.core.topology.result_json import result_to_dict, write_json
    from app.errors import InputError
    from app.workflow.accept import summary
    from app.workflow.survey import check_file

    if args.device_offsets and args.range_offset:
        raise InputError("--device-offsets and --range-offset exclude each other (the device "
                         "offsets include the common one)")
    if args.store_offsets and not args.device_offsets:
        raise InputError("--store-offsets stores the offsets of --device-offsets: give both")
    if args.db and not args.store_offsets:
        raise InputError("--db is the database of --store-offsets: give --store-offsets too")
    db_path = _db_path(args) if args.store_offsets else None
    data = read_ranges(args.ranges, tags=args.tags)
    survey = None
    if args.survey:
        # The one survey check of every command (units, plausible coordinates), as commission.
        anchors = [d for d, t in zip(data.device_ids, data.is_tag) if not t]
        check = check_file(args.survey, anchors)
        if check.problems:
            raise InputError(f"{args.survey}: {check.problems[0].text()}")
        survey = read_survey(args.survey)
    check_output(args.output, [args.ranges, args.survey, db_path], "result JSON")
    th = args.tag_height
    opts = SolveOptions(sigma_uwb_m=args.sigma_uwb, sigma_ga_m=args.sigma_ga,
                        range_offset=args.range_offset, reject_sigma=args.reject_sigma,
                        device_offsets=args.device_offsets,
                        tag_height_m=None if th is None else th[0],
                        tag_height_std_m=TAG_HEIGHT_STD_M if th is None else th[1])
    res = solve_topology(data, survey, opts)
    verdict = _acceptance(data, survey, opts, res) if survey is not None else None
    doc = result_to_dict(res)
    if verdict is not None:
        doc["acceptance"] = verdict.to_dict()
    write_json(args.output, doc, inputs=[args.ranges, args.survey])
    _print_summary(res, args.output)
    if db_path is not None and res.device_offsets is not None:
        _store_offsets(db_path, res.device_offsets)
    if verdict is not None:
        for note in verdict.notes:
            print(f"acceptance: {note}")
        if not verdict.ok:
            raise QualityError(f"{summary(verdict)} (result written to {args.output})")
    if args.max_sigma3 is not None:
        # the same check as `uwbc commission --max-sigma3`: the uncertainty map (eq. 18)
        from app.workflow.solver import heatmap

        worst = heatmap(res).worst_sigma3_m
        if not worst <= args.max_sigma3:
            raise QualityError(f"the worst covered 3-sigma error is {worst:.3f} m, above "
                               f"--max-sigma3 {args.max_sigma3:g} m (result written to "
                               f"{args.output})")
    return 0


def _db_path(args):
    from pathlib import Path

    from app.store import default_db_path

    return Path(args.db) if args.db else default_db_path()


def _store_offsets(db_path, est) -> None:
    """The identifiable device offsets into the calibration database (method "topology"),
    one line per device."""
    from app.store import CalibrationStore
    from app.workflow.topology_delays import store_offsets

    store = CalibrationStore(db_path)
    try:
        lines = store_offsets(store, est)
    finally:
        store.close()
    stored = sum(1 for line in lines if line.status != "not stored")
    for line in lines:
        print(f"offsets: {line.text}")
    print(f"offsets: {stored} of {len(est.offsets)} device(s) stored in {db_path}")


def _acceptance(data, survey, opts, res):
    """The survey judged against the ranges alone (app.core.site.acceptance); None when the
    ranges alone do not determine the anchors (then only the aligned solve's checks)."""
    from app.core.site.acceptance import assess
    from app.core.topology.pipeline import solve_topology
    from app.errors import CalibrationError

    try:
        relative = solve_topology(data, None, opts)
    except CalibrationError as exc:
        log.warning("the survey cannot be checked against the ranges alone: %s", exc)
        return None
    return assess(survey, relative, res)


def _print_summary(res, path: str) -> None:
    import numpy as np

    frame = "relative" if res.relative else "survey frame"
    sig = f"{res.sigma_uwb_m:.3f} m ({'estimated' if res.sigma_estimated else 'given'})"
    print(f"{len(res.ids)} devices located ({frame}), sigma_UWB {sig}, "
          f"{len(res.outliers)} outlier(s) rejected")
    print(f"{'id':<10}{'role':<8}{'x':>9}{'y':>9}{'z':>9}  3-sigma (x, y, z) [m]")
    for k, d in enumerate(res.ids):
        s = 3 * np.sqrt(np.clip(np.diag(res.marginals_m2[k]), 0, None))
        mark = " surveyed" if res.surveyed[k] else ""
        x, y, z = res.positions_m[k]
        print(f"{d:<10}{res.roles[k]:<8}{x:9.3f}{y:9.3f}{z:9.3f}  "
              f"{s[0]:.3f} {s[1]:.3f} {s[2]:.3f}{mark}")
    for o in res.outliers:
        if o.coord is None:
            print(f"outlier {o.from_id}-{o.to_id}: range {o.range_m:.3f} m, residual "
                  f"{o.residual_m:+.3f} m ({o.normalised:+.1f} sigma)")
    if res.range_offset_std_m:
        print(f"range offset {res.range_offset_m:+.3f} m +- {res.range_offset_std_m:.3f} m")
    est = res.device_offsets
    if est is not None:
        print(f"mean link offset {est.mean_link_offset_m:+.3f} m +- "
              f"{est.mean_link_offset_std_m:.3f} m; per device [m]:")
        for o in est.offsets:
            flag = "" if o.identifiable else "  (not identifiable alone)"
            print(f"  {o.device_id:<10}{o.offset_m:+.3f} +- {o.std_m:.3f}  {o.links} links{flag}")
    for w in res.warnings:
        print(f"warning: {w}")
    if not res.success:
        print(f"warning: the fit did not converge ({res.message})")
    print(f"result written to {path}")
