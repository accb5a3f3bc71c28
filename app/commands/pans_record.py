"""``uwbc pans-record``: anchor-to-tag distances from a stock DWM1001 PANS tag (``lec``).

Writes the ranges CSV of INTERFACES (``from,to,range_m``: ``from`` the anchor's 4-hex-digit
PANS id, ``to`` the tag stop id) with the extra columns time_s, the tag position the tag
reported (tag_x, tag_y, tag_z, tag_qf; empty without POS) and the anchor position it
reported (anchor_x, anchor_y, anchor_z).

With ``--split-stops TOL_M`` the tag is carried from stop to stop: a new stop starts when the
distance to any anchor seen in the current stop differs from that stop's mean by more than
TOL_M on two lines in a row (one such line alone is a spike and stays in the stop). Stops
with fewer than ``--min-stop-lines`` lines are the walk between stops and are not written.
Stop k (from 1) is named ``<tag>_<k>``, e.g. T1_1, T1_2, which ``solve``'s default ``T*``
tag pattern matches.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Sequence

from app.core.files.tables import format_float, write_csv
from app.errors import InputError, LinkError
from app.link.pans import BAUDRATE, MAX_DISTANCE_M, LecLine, PansSession
from app.link.transport import SerialLink

HEADER = ("from", "to", "range_m", "time_s", "tag_x", "tag_y", "tag_z", "tag_qf",
          "anchor_x", "anchor_y", "anchor_z")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "pans-record", help="record anchor-to-tag distances from a DWM1001 PANS tag shell",
        description="Open the PANS shell of a DWM1001 tag (115200 8N1), stream 'lec' lines "
        "for S seconds and write them as a ranges CSV. Damaged lines are rejected and counted.")
    p.add_argument("port", metavar="PORT", help="serial port path or pyserial URL of the tag")
    p.add_argument("--seconds", type=float, required=True, metavar="S", help="how long to record")
    p.add_argument("-o", "--output", required=True, metavar="RANGES.csv", help="ranges CSV to write")
    p.add_argument("--tag", default="T1", metavar="ID", help="tag id in the 'to' column (default T1)")
    p.add_argument("--split-stops", type=float, metavar="TOL_M",
                   help="one tag stop per stationary segment: a new stop when a distance moves "
                   "by more than TOL_M (ids <tag>_1, <tag>_2, ...)")
    p.add_argument("--min-stop-lines", type=int, default=10, metavar="N",
                   help="with --split-stops: segments with fewer lines are movement, not "
                   "written (default 10)")
    p.add_argument("--timeout", type=float, default=3.0, metavar="S",
                   help="wait this long for the prompt and each reply (default 3)")
    p.add_argument("--max-range", type=float, default=MAX_DISTANCE_M, metavar="M",
                   help=f"distances above this reject the line (default {MAX_DISTANCE_M:g})")
    p.set_defaults(func=run)


def split_stops(lines: Sequence[LecLine], tol_m: float, min_lines: int) -> list[int | None]:
    """Stop number (0-based) of each line, None for lines while moving or without anchors.

    A line starts a new segment when it and the next line both differ from the segment's
    mean distance to some common anchor by more than tol_m (or share no anchor with it).
    """
    seg_of: list[int] = [-1] * len(lines)
    sums: dict[str, list[float]] = {}
    seg = -1
    pending: int | None = None

    def moved(line: LecLine) -> bool:
        common = [a for a in line.anchors if a.anchor_id in sums]
        return not common or any(
            abs(a.distance_m - sums[a.anchor_id][0] / sums[a.anchor_id][1]) > tol_m for a in common)

    def add(i: int) -> None:
        seg_of[i] = seg
        for a in lines[i].anchors:
            s = sums.setdefault(a.anchor_id, [0.0, 0])
            s[0] += a.distance_m
            s[1] += 1

    for i, line in enumerate(lines):
        if not line.anchors:
            continue
        if seg < 0:
            seg = 0
            add(i)
        elif pending is None:
            if moved(line):
                pending = i
            else:
                add(i)
        elif moved(line):  # two lines in a row away from the stop: it moved at `pending`
            seg, sums = seg + 1, {}
            add(pending)
            pending = i if moved(line) else None
            if pending is None:
                add(i)
        else:  # `pending` alone was a spike: it stays in the stop, out of the mean
            seg_of[pending] = seg
            pending = None
            add(i)
    if pending is not None:
        seg_of[pending] = seg + 1
    counts: dict[int, int] = {}
    for s in seg_of:
        counts[s] = counts.get(s, 0) + 1
    kept = sorted(s for s, n in counts.items() if s >= 0 and n >= min_lines)
    number = {s: k for k, s in enumerate(kept)}
    return [number.get(s) for s in seg_of]


def _rows(items, ids: Sequence[str | None]):
    for (t, line), tag_id in zip(items, ids):
        if tag_id is None:
            continue
        tag = line.tag_position_m
        pos = [format_float(v, 3) for v in tag] if tag else ["", "", ""]
        qf = "" if line.quality is None else str(line.quality)
        for a in line.anchors:
            yield (a.anchor_id, tag_id, format_float(a.distance_m, 3), format_float(t, 3), *pos,
                   qf, *(format_float(v, 3) for v in a.anchor_position_m))


def run(args: argparse.Namespace) -> int:
    if not args.seconds > 0:
        raise InputError(f"--seconds must be positive, not {args.seconds:g}")
    if args.split_stops is not None and not args.split_stops > 0:
        raise InputError(f"--split-stops must be a positive distance in metres, not {args.split_stops:g}")
    if args.min_stop_lines < 1 or not args.timeout > 0 or not args.max_range > 0:
        raise InputError("--min-stop-lines, --timeout and --max-range must be positive")
    if not args.tag.strip() or "," in args.tag:
        raise InputError(f"--tag {args.tag!r}: give a non-empty id without commas")
    folder = Path(args.output).parent
    if not folder.is_dir():  # before recording, so nothing recorded is lost to a typo
        raise InputError(f"{args.output}: folder {folder} does not exist")
    port = SerialLink(args.port, baudrate=BAUDRATE)
    port.open()  # LinkError (exit 3) when it cannot be opened
    interrupted = False
    failure: LinkError | None = None
    accepted: list[tuple[float, LecLine]] = []
    try:
        session = PansSession(port, name=args.port, timeout_s=args.timeout,
                              max_distance_m=args.max_range)
        session.wake()
        try:
            for item in session.stream(args.seconds):
                if item.line is not None:
                    accepted.append((item.time_s, item.line))
        except KeyboardInterrupt:
            interrupted = True  # keep what was recorded
        except LinkError as exc:  # unplugged mid-way: write what came, then fail
            if not accepted:
                raise
            failure = exc
    finally:
        port.close()  # safe on an unplugged port
    stats = session.stats
    if args.split_stops is None:
        ids: list[str | None] = [args.tag] * len(accepted)
        stops_note = ""
    else:
        numbers = split_stops([line for _, line in accepted], args.split_stops, args.min_stop_lines)
        ids = [None if k is None else f"{args.tag}_{k + 1}" for k in numbers]
        n_stops = len({k for k in numbers if k is not None})
        moving = sum(k is None and bool(line.anchors) for k, (_, line) in zip(numbers, accepted))
        stops_note = f"; {n_stops} tag stops, {moving} lines while moving not written"
    n_rows = write_csv(args.output, HEADER, _rows(accepted, ids))
    total = stats.accepted + stats.rejected
    print(f"pans-record: {total} lec lines from {args.port}: {stats.summary()}; "
          f"wrote {n_rows} ranges to {args.output}{stops_note}")
    if failure is not None:
        raise failure
    if interrupted:
        print("uwbc pans-record: interrupted; what was recorded is written", file=sys.stderr)
        return 130
    if total == 0:
        raise LinkError(f"no lec lines from {args.port} in {args.seconds:g} s: is the board a "
                        "tag with anchors in range and its location engine running?")
    return 0
