"""``uwbc devices``: the devices of the calibration database with their coefficients."""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

from app.core.files.outputs import check_output, csv_row
from app.store import CalibrationStore, default_db_path
from app.store.listing import COLUMNS, DeviceRow, device_table
from app.store.opening import writable

_TABLE = (("id", "id"), ("eui", "EUI-64"), ("role", "role"), ("uwb_config", "configuration"),
          ("hw_delay_ns", "hw delay [ns]"), ("a4_m", "a4 [m]"), ("clock_ppm", "clock [ppm]"),
          ("calibrated_at", "calibrated"), ("site", "site"))


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "devices", help="devices known to the calibration database with their coefficients",
        description="List the devices of the calibration database with the calibration in force "
        "per UWB configuration (hardware delay, bias offset a4, clock offset). Also exports and "
        "imports calibrations to merge two laptops' fleets.")
    p.add_argument("--db", metavar="PATH", type=Path,
                   help=f"calibration database (default: {default_db_path()})")
    p.add_argument("--csv", action="store_true",
                   help="print CSV to stdout: " + ",".join(COLUMNS))
    p.add_argument("--export", metavar="FILE", type=Path,
                   help="write every device and its calibration history to FILE (JSON)")
    p.add_argument("--import", dest="import_file", metavar="FILE", type=Path,
                   help="merge an export FILE into the database; conflicts keep the better "
                   "measurement (smaller uncertainty, then newer) and are all reported")
    p.set_defaults(func=run)


def _cell(value: object) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.10g}"
    return str(value)


def _table_cell(row: DeviceRow, key: str) -> str:
    if key == "hw_delay_ns" and row.hw_delay_ns is not None:
        std = "" if row.hw_delay_std_ns is None else f" +- {row.hw_delay_std_ns:.3f}"
        return f"{row.hw_delay_ns:.3f}{std}"
    if key == "a4_m" and row.a4_m is not None:
        return f"{row.a4_m:+.4f}"
    if key == "clock_ppm" and row.clock_ppm is not None:
        return f"{row.clock_ppm:+.3f}" + (" (rel)" if row.clock_kind == "relative" else "")
    if key == "calibrated_at" and row.calibrated_at:
        return row.calibrated_at[:10]
    return _cell(getattr(row, key))


def print_table(rows: list[DeviceRow], out=None) -> None:
    """A readable fixed-width table (to ``out``, default the current sys.stdout)."""
    out = sys.stdout if out is None else out
    cells = [[_table_cell(r, k) for k, _ in _TABLE] for r in rows]
    heads = [h for _, h in _TABLE]
    widths = [max(len(h), *(len(c[i]) for c in cells)) for i, h in enumerate(heads)]
    print("  ".join(h.ljust(w) for h, w in zip(heads, widths)).rstrip(), file=out)
    for c in cells:
        print("  ".join(v.ljust(w) for v, w in zip(c, widths)).rstrip(), file=out)


def print_csv(rows: list[DeviceRow], out=None) -> None:
    """CSV with the columns of :data:`app.store.listing.COLUMNS` (default: sys.stdout)."""
    out = sys.stdout if out is None else out
    w = csv.writer(out, lineterminator="\n")
    w.writerow(COLUMNS)
    for r in rows:
        w.writerow(csv_row(_cell(getattr(r, c)) for c in COLUMNS))


def run(args: argparse.Namespace) -> int:
    path = args.db if args.db is not None else default_db_path()
    if args.export is not None:
        # Refused before the database is opened: the export must never replace it.
        check_output(args.export, [path, args.import_file], "fleet export")
    if args.import_file is None and not (path.exists() and path.stat().st_size > 0):
        # Listing or exporting never creates a database.
        if args.export is not None:
            print(f"uwbc devices: no calibration database at {path}: nothing to export",
                  file=sys.stderr)
            return 2
        if args.csv:
            print_csv([])
            print(f"no devices (no calibration database at {path} yet)", file=sys.stderr)
        else:
            print(f"no devices (no calibration database at {path} yet)")
        return 0
    # A database this user may not write (or in a folder they may not write) is listed and
    # exported read-only: nothing is created beside it and nothing in it changes.
    read_only = args.import_file is None and not writable(path)
    with CalibrationStore(path, read_only=read_only) as store:
        if args.import_file is not None:
            report = store.import_calibrations(args.import_file)
            for line in report.lines():
                print(line)
        if args.export is not None:
            doc = store.export_calibrations(args.export)
            print(f"exported {len(doc['devices'])} device(s) to {args.export}")
        if args.import_file is not None or args.export is not None:
            return 0
        rows = device_table(store)
    if args.csv:
        print_csv(rows)
        if not rows:
            print("no devices", file=sys.stderr)
    elif rows:
        print_table(rows)
    else:
        print(f"no devices in {path}")
    return 0
