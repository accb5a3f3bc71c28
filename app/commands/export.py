"""``uwbc export``: anchor coordinates for the positioning system (CSV, JSON, LPS YAML)."""

from __future__ import annotations

import argparse
import sys

import numpy as np

from app.core.outputs import check_output, lps_yaml, write_text
from app.core.tables import format_float, write_csv
from app.core.topology_io import read_result, result_to_dict, write_json
from app.errors import InputError

FORMATS = ("csv", "json", "lps-yaml")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "export", help="anchor coordinates file",
        description="Write the anchors of a solve result for the positioning system.",
        epilog="csv: id,x,y,z,sigma_x,sigma_y,sigma_z [m]; json: the result with the anchors "
        "only; lps-yaml: the Loco Positioning System mapping 'ID: {x: .., y: .., z: ..}'.")
    p.add_argument("result", metavar="RESULT.json", help="output of uwbc solve")
    p.add_argument("--format", required=True, choices=FORMATS, help="file format")
    p.add_argument("-o", "--output", required=True, metavar="FILE", help="output file")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    res = read_result(args.result)
    idx = [k for k, r in enumerate(res.roles) if r == "anchor"]
    if not idx:
        raise InputError(f"{args.result}: the result has no anchors")
    out = check_output(args.output, [args.result], "export output")
    if args.format == "csv":
        rows = []
        for k in idx:
            s = np.sqrt(np.clip(np.diag(res.marginals_m2[k]), 0, None))
            rows.append([res.ids[k], *(format_float(v, 4) for v in res.positions_m[k]),
                         *(format_float(v, 4) for v in s)])
        write_csv(out, ["id", "x", "y", "z", "sigma_x", "sigma_y", "sigma_z"], rows,
                  inputs=[args.result])
    elif args.format == "json":
        doc = result_to_dict(res)
        doc["devices"] = [d for d in doc["devices"] if d["role"] == "anchor"]
        write_json(out, doc, inputs=[args.result])
    else:
        frame = "relative frame" if res.relative else "survey frame"
        write_text(out, lps_yaml([res.ids[k] for k in idx], [res.positions_m[k] for k in idx],
                                 f"anchor positions [m] from uwbc solve ({frame})"),
                   inputs=[args.result], what="LPS YAML output")
    if res.relative:
        print("note: the coordinates are relative (the solve had no survey)", file=sys.stderr)
    print(f"{len(idx)} anchors written to {out}")
    return 0
