"""``uwbc heatmap``: localization-uncertainty map (paper eq. 18) as CSV or PNG."""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path

import numpy as np

from app.commands.solve import positive_m
from app.core.uncertainty.heatmap import anchor_ellipsoids, heatmap_grid
from app.core.files.tables import format_float, write_csv
from app.core.topology.result_json import read_result
from app.errors import InputError


def _bounds(text: str) -> tuple[float, float, float, float]:
    parts = text.split(",")
    try:
        vals = tuple(float(v) for v in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected X0,X1,Y0,Y1 in metres") from None
    if len(vals) != 4 or not all(math.isfinite(v) for v in vals):
        raise argparse.ArgumentTypeError(f"{text!r}: expected four numbers X0,X1,Y0,Y1")
    if not (vals[0] < vals[1] and vals[2] < vals[3]):
        raise argparse.ArgumentTypeError(f"{text!r}: need X0 < X1 and Y0 < Y1")
    return vals


def _height(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite height")
    return v


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "heatmap", help="localization-uncertainty map",
        description="For a grid of tag positions at height --z, the worst-direction 3-sigma "
        "horizontal localization error (3 sqrt of the largest eigenvalue of the xy block of "
        "Cov[t], paper eq. 18), including the anchors' own uncertainty from the solve.",
        epilog="CSV output: x,y,sigma3_m, empty where fewer than 3 anchors are within the "
        "radio range (not covered). PNG output: colour map with a colour bar in metres, the "
        "anchors with their 3-sigma ellipses (xy), not-covered cells grey.")
    p.add_argument("result", metavar="RESULT.json", help="output of uwbc solve")
    p.add_argument("-o", "--output", required=True, metavar="OUT.csv|OUT.png",
                   help="output file; the extension chooses CSV or PNG")
    p.add_argument("--z", type=_height, metavar="M",
                   help="tag height [m] (default: median height of the tag stops in the "
                   "result; without tag stops 1 m below the lowest anchor)")
    p.add_argument("--step", type=positive_m, metavar="M",
                   help="grid spacing [m] (default: about 200 cells along the longer side, "
                   "the nearest 1, 2, 2.5 or 5 x 10^k m)")
    p.add_argument("--bounds", type=_bounds, metavar="X0,X1,Y0,Y1",
                   help="map area [m] (default: the anchors' bounding box plus 5 %% each side, "
                   "at least 0.5 m); write --bounds=-5,25,-5,20 when X0 is negative")
    p.add_argument("--radio-range", type=positive_m, metavar="M",
                   help="anchors farther than this are not seen (default: the longest range "
                   "measured in the solve)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    out = Path(args.output)
    ext = out.suffix.lower()
    if ext not in (".csv", ".png"):
        raise InputError(f"{out}: the output must end in .csv or .png")
    res = read_result(args.result)
    g = heatmap_grid(res, bounds=args.bounds, step_m=args.step, z_m=args.z,
                     radio_range_m=args.radio_range)
    covered = np.isfinite(g.sigma3_m)
    if ext == ".csv":
        gx, gy = np.meshgrid(g.x_m, g.y_m)
        rows = ((format_float(x, 4), format_float(y, 4), format_float(s, 5))
                for x, y, s in zip(gx.ravel(), gy.ravel(), g.sigma3_m.ravel()))
        write_csv(out, ["x", "y", "sigma3_m"], rows)
    else:
        if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
        from app.gui.heatmap_image import render_png  # Qt only for the image

        render_png(out, g, anchor_ellipsoids(res), relative=res.relative)
    share = 100.0 * covered.mean()
    if covered.any():
        lo, hi = np.nanmin(g.sigma3_m), np.nanmax(g.sigma3_m)
        print(f"{g.sigma3_m.shape[1]} x {g.sigma3_m.shape[0]} cells at z = {g.z_m:.2f} m, "
              f"step {g.step_m:g} m: 3-sigma {lo:.3f} .. {hi:.3f} m, {share:.0f} % covered "
              f"(radio range {g.radio_range_m:g} m)")
    else:
        print(f"no cell sees 3 anchors within the radio range {g.radio_range_m:g} m")
    print(f"written to {out}")
    return 0
