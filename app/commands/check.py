"""``uwbc check``: the revisit of a commissioned site: have anchors moved? (docs/commissioning.md)"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from pathlib import Path

from app.commands.commission import _positive


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "check", help="revisit a commissioned site: name the anchors that moved",
        description="The anchors range to each other again; each anchor's ranges are tested "
        "against the positions of the stored result (its chi-square over its links, "
        "Bonferroni over the anchors). Anchors that moved are named with the size of the move "
        "and located again holding the unmoved ones, so the world frame is kept; DIR/result.json "
        "is the updated result with a top-level \"moved\": [ids]. The hardware delays come from "
        "the calibration database of the commissioning.",
        epilog="Exit codes: 0 intact (no anchor moved); 1 an anchor moved (named); 2 bad input "
        "(site, result, devices the database does not know); 3 a device or link failure.")
    p.add_argument("--simulate", metavar="SITE", required=True,
                   help="site JSON of the simulated installation (as it is now)")
    p.add_argument("--result", metavar="RESULT.json", required=True,
                   help="the commissioning's result (uwbc commission -o DIR: DIR/result.json)")
    p.add_argument("-o", "--output", metavar="DIR", required=True, help="folder for the updated result")
    p.add_argument("--db", metavar="PATH", help="calibration database (default: $UWBC_DB, else "
                   "the user's data folder)")
    p.add_argument("--speed", type=_positive, default=2.0,
                   help="simulated seconds per real second (default 2)")
    p.add_argument("--seconds", type=_positive, default=6.0, metavar="S",
                   help="device seconds the anchors range before the test (default 6)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from app.store import CalibrationStore, default_db_path
    from app.workflow.revisit import check, check_inputs

    t0 = time.monotonic()
    stop = threading.Event()

    def progress(fraction: float, text: str) -> None:
        print(f"uwbc check: [{time.monotonic() - t0:6.1f} s] {100 * fraction:4.0f} % {text}",
              file=sys.stderr, flush=True)

    check_inputs(args.simulate, args.result, args.output)  # bad input: before the database
    store = CalibrationStore(Path(args.db) if args.db else default_db_path())
    try:
        report = check(args.simulate, args.result, args.output, store, speed=args.speed,
                       seconds=args.seconds, progress=progress, should_stop=stop.is_set)
    finally:
        store.close()
    print(f"{'anchor':<8}{'links':>6}{'chi2':>10}{'p':>10}  verdict", file=sys.stderr)
    from app.workflow.solver import natural_key

    for t in sorted(report.tests, key=lambda t: natural_key(t.id)):
        verdict = (f"MOVED by {t.move_m:.3f} m, now at "
                   + ", ".join(f"{v:.3f}" for v in t.position_m) if t.moved else "in place")
        p = f"{t.p_value:.1e}" if math.isfinite(t.p_value) else "-"
        print(f"{t.id:<8}{t.links:>6}{t.chi2:>10.1f}{p:>10}  {verdict}", file=sys.stderr)
    print(f"uwbc check: updated result in {report.files['result']}", file=sys.stderr)
    if report.moved:
        print(f"uwbc check: anchor(s) moved: {', '.join(report.moved)} (located again, the others "
              "held; see result.json \"moved\")", file=sys.stderr)
        return 1
    print("uwbc check: the site is intact: no anchor moved", file=sys.stderr)
    return 0
