"""``uwbc commission``: the whole commissioning flow without a GUI (docs/commissioning.md)."""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import time
from pathlib import Path

from app.commands import SignalFlag

from app.commands.solve import tag_height

log = logging.getLogger(__name__)


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not a number") from None
    if not v > 0:
        raise argparse.ArgumentTypeError(f"{text} must be positive")
    return v


def _count(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not a whole number") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"{text} must be at least 1")
    return v


def _stops(text: str) -> tuple[int, ...]:
    out = []
    for part in text.split(","):
        part = part.strip()
        try:
            if "-" in part:
                lo, hi = (int(v) for v in part.split("-", 1))
                if hi < lo or hi - lo > 10_000:
                    raise argparse.ArgumentTypeError(f"'{text}': {part} is not a range of stops")
                out += list(range(lo, hi + 1))
            else:
                out.append(int(part))
        except ValueError:
            raise argparse.ArgumentTypeError(f"'{text}': expected stop numbers like 1,2,5-8") from None
    if not out or min(out) < 1:
        raise argparse.ArgumentTypeError(f"'{text}': stop numbers start at 1")
    return tuple(k - 1 for k in dict.fromkeys(out))


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "commission", help="the whole commissioning flow without a GUI",
        description="Connect, calibrate the devices (hardware-delay pairs, clock offsets, the "
        "shipped RSSI-bias shape), discover the topology from anchor-to-anchor ranges and a tag "
        "carried to every stop, align it to the survey, map the localization uncertainty and "
        "export everything, over the same serial stack as the wizard. With --simulate the "
        "simulator's control channel does the technician's part (placing pairs, the laser "
        "meter, carrying the tag). Progress on stderr; at the end, where the results went. "
        "An interrupted run (Ctrl-C, a crash, kill -9) resumes when the same command is started "
        "again with the same --db and -o: what was recorded is not recorded again.",
        epilog="Exit codes: 0 done; 1 a quality check failed (--max-sigma3) or the solve did "
        "not succeed; 2 bad input (site, survey, option); 3 a device or link failure.")
    p.add_argument("--simulate", metavar="SITE", required=True,
                   help="site JSON of the simulated installation")
    p.add_argument("--survey", metavar="SURVEY.csv", required=True,
                   help="surveyed anchors id,x,y,z[,std_m] in metres; empty cell = not measured")
    p.add_argument("-o", "--output", metavar="DIR", required=True, help="folder for the results")
    p.add_argument("--db", metavar="PATH", help="calibration database (default: $UWBC_DB, else "
                   "the user's data folder)")
    p.add_argument("--speed", type=_positive, default=2.0,
                   help="simulated seconds per real second (default 2; 1 is real time)")
    p.add_argument("--stop-seconds", type=_positive, default=3.0, metavar="S",
                   help="time the tag stays at each stop, in device seconds (default 3)")
    p.add_argument("--stops", type=_stops, metavar="LIST",
                   help="tag stops to visit, e.g. 1-6,9 (default: every stop of the site)")
    p.add_argument("--min-ranges", type=_count, default=10, metavar="N",
                   help="ranges an anchor needs to a stop for the stop to count (default 10)")
    p.add_argument("--pair-exchanges", type=_count, default=60, metavar="N",
                   help="DS-TWR exchanges recorded per hardware-delay pair (default 60)")
    p.add_argument("--recalibrate", action="store_true",
                   help="calibrate every device again, even those the database knows")
    p.add_argument("--write-devices", action="store_true",
                   help="also store each device's calibration in its own memory")
    p.add_argument("--reference-clock", metavar="ID",
                   help="the device fed by a reference clock: clock offsets are then absolute "
                   "(eq. 6); otherwise relative to the first anchor")
    p.add_argument("--sigma-uwb", type=_positive, metavar="M",
                   help="range sigma for the solve [m] (default: estimated from the data)")
    p.add_argument("--tag-height", type=tag_height, metavar="M[:STD]",
                   help="the tag rides on a tripod at height M in the survey frame, std STD "
                   "(default 0.05 m): soft height rows for the tag stops in the solve")
    p.add_argument("--device-offsets", action="store_true",
                   help="estimate one range offset per device with the positions in the solve "
                   "(devices without hardware-delay calibration); see uwbc solve")
    p.add_argument("--heatmap-step", type=_positive, metavar="M",
                   help="heatmap cell size [m] (default: about 200 cells across)")
    p.add_argument("--max-sigma3", type=_positive, metavar="M",
                   help="quality check: exit 1 (after writing) if the heatmap's worst covered "
                   "3-sigma error exceeds M metres")
    p.add_argument("--verify", metavar="POINTS.csv",
                   help="verification points id,x,y,z[,std_m] (tape-measured, metres): the tag "
                   "is put on each after the solve and located; verification.csv compares the "
                   "error with the predicted 3-sigma there")
    p.add_argument("--floor-plan", metavar="PLAN.json",
                   help="floor-plan placement: {\"image\": \"hall.png\", \"points\": [two points "
                   "{\"pixel\": [u, v], \"x\": .., \"y\": ..} or {\"pixel\": [u, v], \"anchor\": "
                   "\"A1\"}]}; the image a PNG, JPEG or PDF (\"page\": N, \"dpi\": 150: "
                   "the pixels of that page at that resolution); drawn under heatmap.png and in "
                   "report.pdf")
    p.add_argument("--technician", metavar="NAME", help="who commissions the site (for report.pdf)")
    p.add_argument("--timeout", type=_positive, default=60.0, metavar="S",
                   help="give up on a pair or a stop after S seconds without enough data (default 60)")
    p.add_argument("--restart", action="store_true",
                   help="start again from the first step even when the database holds an "
                   "interrupted run for this site and output folder (default: resume it)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from app.store import CalibrationStore, default_db_path
    from app.workflow.commission import CommissionOptions, check_inputs, commission

    if not 0.01 <= args.speed <= 100:
        from app.errors import InputError

        raise InputError(f"--speed {args.speed:g}: expected 0.01 ... 100")
    opts = CommissionOptions(speed=args.speed, stop_seconds=args.stop_seconds, stops=args.stops,
                             min_ranges_per_link=args.min_ranges, pair_exchanges=args.pair_exchanges,
                             recalibrate=args.recalibrate, write_devices=args.write_devices,
                             reference_clock=args.reference_clock, sigma_uwb_m=args.sigma_uwb,
                             max_sigma3_m=args.max_sigma3, heatmap_step_m=args.heatmap_step,
                             timeout_s=args.timeout, tag_height=args.tag_height,
                             device_offsets=args.device_offsets,
                             verify_path=args.verify, technician=args.technician or "",
                             restart=args.restart)
    t0 = time.monotonic()
    stop = SignalFlag()  # set from signal handlers: no lock

    def progress(fraction: float, text: str) -> None:
        head = "      " if fraction < 0 else f"{100 * fraction:4.0f} %"
        print(f"uwbc commission: [{time.monotonic() - t0:6.1f} s] {head} {text}", file=sys.stderr,
              flush=True)

    plan = None

    def renderer(path, grid, ellipses, relative=False):
        if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
        from app.gui.heatmap_image import render_png  # Qt only for the picture

        render_png(path, grid, ellipses, relative=relative, plan=plan)

    def reporter(path, content):
        if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
        from dataclasses import replace

        from app.gui.report import write_pdf  # Qt only for the PDF

        write_pdf(path, replace(content, floor_plan=plan.image) if plan is not None else content)

    _, check, _ = check_inputs(args.simulate, args.survey, args.output, opts)  # bad input first
    if args.floor_plan:
        from app.workflow.floorplans import load_plan

        sv = check.survey
        plan = load_plan(args.floor_plan, {d: p for d, p in zip(sv.ids, sv.xyz_m)})
    previous = {s: signal.signal(s, stop.set) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        store = CalibrationStore(Path(args.db) if args.db else default_db_path())
    except BaseException:
        for s, h in previous.items():
            signal.signal(s, h)
        raise
    try:
        report = commission(args.simulate, args.survey, args.output, store, opts,
                            progress=progress, should_stop=stop.is_set, renderer=renderer,
                            reporter=reporter)
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        store.close()
    for w in dict.fromkeys(report.warnings):
        print(f"uwbc commission: warning: {w}", file=sys.stderr)
    print(f"uwbc commission: results in {report.out_dir}/:", file=sys.stderr)
    for kind, path in report.files.items():
        print(f"  {path.name:<24} {kind.replace('_', ' ')}", file=sys.stderr)
    print(f"uwbc commission: calibrations and the result saved in {report.db_path} "
          f"(session {report.session_id}); lost events: {report.lost}", file=sys.stderr)
    return 0
