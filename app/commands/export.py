"""``uwbc export``: anchor coordinates for the positioning system (CSV, JSON, LPS YAML).

One writer per format: the commissioning's own (app.workflow.solver), so ``uwbc export``
of a result.json gives the same anchors.csv, anchors.json and anchors.yaml (with
``*_lps_ids.csv`` beside it) as ``uwbc commission`` wrote.
"""

from __future__ import annotations

import argparse
import sys

from app.core.files.outputs import check_output
from app.core.topology.result_json import read_result
from app.errors import InputError
from app.workflow import solver

FORMATS = ("csv", "json", "lps-yaml")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "export", help="anchor coordinates file",
        description="Write the anchors of a solve result for the positioning system.",
        epilog="csv: id,x,y,z,sigma_x,sigma_y,sigma_z,sigma_level [m, 1-sigma], sorted by id; "
        "json: the result with the anchors only; lps-yaml: the Loco Positioning System "
        "mapping 'N: {x: .., y: .., z: ..}' with integer anchor ids 0-255, and FILE_lps_ids.csv "
        "(lps_id,label) beside it saying which anchor each number is.")
    p.add_argument("result", metavar="RESULT.json", help="output of uwbc solve")
    p.add_argument("--format", required=True, choices=FORMATS, help="file format")
    p.add_argument("-o", "--output", required=True, metavar="FILE", help="output file")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    res = read_result(args.result)
    if not any(r == "anchor" for r in res.roles):
        raise InputError(f"{args.result}: the result has no anchors")
    inputs = [args.result]
    out = check_output(args.output, inputs, "export output")
    if args.format == "csv":
        solver.write_anchors_csv(out, res, inputs=inputs)
    elif args.format == "json":
        solver.write_anchors_json(out, res, inputs=inputs)
    else:
        # both outputs checked before either is written: a refused one leaves nothing behind
        ids_path = check_output(solver.lps_ids_path(out), [*inputs, out], "LPS id mapping")
        ids = solver.lps_ids([d for d, r in zip(res.ids, res.roles) if r == "anchor"])
        solver.write_lps_ids_csv(ids_path, ids, inputs=inputs)
        solver.write_anchors_lps_yaml(out, res, inputs=inputs, source="uwbc solve")
        print(f"anchor numbers and their labels written to {ids_path}")
    if res.relative:
        print("note: the coordinates are relative (the solve had no survey)", file=sys.stderr)
    n = sum(r == "anchor" for r in res.roles)
    print(f"{n} anchors written to {out}")
    return 0
