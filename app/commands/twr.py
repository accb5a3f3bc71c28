"""``uwbc twr``: ranges and clock offsets from raw DW1000 timestamps (paper eq. 1, 2, 5, 7)."""

from __future__ import annotations

import argparse
import logging

import numpy as np

from app.core.ranging.clock import RATIO_MODES, successive_ratio
from app.core.ranging.constants import SPEED_OF_LIGHT_AIR_M_S
from app.core.ranging.exchange import TIMESTAMP_FIELDS
from app.core.files.tables import Column, read_csv, write_csv
from app.core.ranging.timestamps import choose_counter_bits, out_of_range
from app.core.ranging.twr import ranges_from_stamps
from app.errors import InputError

log = logging.getLogger(__name__)

OUTPUT_COLUMNS = ("ds_twr_m", "ss_twr_m", "ss_twr_cfo_m", "responder_ppm", "ratio_source")

DESCRIPTION = """\
Compute ranges from the raw timestamps of an exchanges CSV (one DS-TWR exchange per row:
poll_tx, resp_rx, final_tx on the initiator's clock; poll_rx, resp_tx, final_rx on the
responder's; integer device ticks of 15.65 ps). The output is the input, every column passed
through, plus:
  ds_twr_m       DS-TWR, eq. 2 on the wrapped differences in float64 (needs the Final)
  ss_twr_m       SS-TWR, eq. 1, uncorrected
  ss_twr_cfo_m   SS-TWR with relative clock calibration, eq. 7 (needs a clock ratio)
  responder_ppm  1e6 x ((R_B + D_B) / (R_A + D_A) - 1): the responder's clock rate relative to
                 the initiator's, positive when the responder's clock runs fast
  ratio_source   where the clock ratio came from: final, successive or empty
Rows without the Final timestamps still get ss_twr_m; ss_twr_cfo_m and responder_ppm come
from successive exchanges of the same initiator/responder pair when possible (the Poll-to-Poll
interval seen by both clocks); cells that cannot be computed are empty.
Optional columns used: initiator, responder (pairs for successive exchanges), time_s (host
receive time [s]: counts counter wraps between exchanges, and orders the rows when every
row has one)."""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("twr", help="ranges and clock offsets from raw timestamps",
                       description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("input", metavar="IN.csv", help="exchanges CSV")
    p.add_argument("-o", "--output", required=True, metavar="OUT.csv", help="output CSV")
    p.add_argument("--speed-of-light", type=float, default=SPEED_OF_LIGHT_AIR_M_S, metavar="M_PER_S",
                   help="propagation speed [m/s] (default %(default).0f, air, as Decawave's code; "
                        "vacuum is 299792458)")
    p.add_argument("--counter-bits", choices=("auto", "32", "40"), default="auto",
                   help="width of the timestamp counter: 40 for DW1000 timestamps, 32 for logs "
                        "that keep only the low 32 bits (signed or unsigned). auto (default): 32 "
                        "if any value is negative or all are below 2^32, 40 if any is 2^32 or "
                        "more; the reason is logged (-v)")
    p.add_argument("--clock-ratio", choices=RATIO_MODES, default="auto",
                   help="source of the clock ratio for ss_twr_cfo_m and responder_ppm: final (eq. "
                        "5 from the exchange's own Final), successive (successive exchanges of "
                        "the pair), auto (default: final where present, else successive), none")
    p.add_argument("--ratio-window", type=int, default=4, metavar="N",
                   help="successive ratio: median over up to 2N neighbouring intervals of the "
                        "pair (default %(default)s)")
    p.add_argument("--integer-tof", action="store_true",
                   help="cut the DS-TWR time of flight to whole ticks before converting to metres, "
                        "as firmware that keeps it in an int64 does (steps of 4.7 mm); default: "
                        "eq. 2 in float64")
    p.set_defaults(func=run)


def _columns() -> list[Column]:
    cols = [Column(name, "int", required=name not in ("final_tx", "final_rx"), allow_empty=True)
            for name in TIMESTAMP_FIELDS]
    cols += [Column("initiator", "str", required=False, allow_empty=True),
             Column("responder", "str", required=False, allow_empty=True),
             Column("time_s", "float", required=False, allow_empty=True)]
    return cols


def _fmt(values: np.ndarray, digits: int) -> list[str]:
    return [f"{v:.{digits}f}" if v == v else "" for v in values.tolist()]


def run(args: argparse.Namespace) -> int:
    c = float(args.speed_of_light)
    if not (1.0e8 <= c <= 3.0e8):
        raise InputError(f"--speed-of-light {args.speed_of_light}: expected metres per second "
                         "between 1e8 and 3e8 (air: 299702547)")
    if args.ratio_window < 1:
        raise InputError(f"--ratio-window {args.ratio_window}: must be 1 or more")
    table = read_csv(args.input, _columns(), what="exchanges")
    present = {k: table[k] for k in TIMESTAMP_FIELDS if k in table}
    missing = {k: table.missing[k] for k in present}
    filled = {k: v[~missing[k]] for k, v in present.items()}
    choice = choose_counter_bits(filled, args.counter_bits)
    log.info("%s: %s", args.input, choice.reason)
    for name, v in present.items():
        bad = out_of_range(v, choice.bits) & ~missing[name]
        if bad.any():
            i = int(np.argmax(bad))
            raise InputError(f"{table.where(i, name)}: {int(v[i])} is not a {choice.bits}-bit "
                             "timestamp (see --counter-bits)")
    n = len(table)
    has_final = np.ones(n, dtype=bool)
    for name in TIMESTAMP_FIELDS:
        has_final &= ~missing[name] if name in present else False
    pair = None
    if "initiator" in table and "responder" in table:
        pair = np.array([f"{x}\x1f{y}" for x, y in zip(table["initiator"], table["responder"])],
                        dtype=object)
    time_s = table["time_s"] if "time_s" in table else None
    successive = None
    if args.clock_ratio == "successive" or (args.clock_ratio == "auto" and not has_final.all()):
        if choice.bits == 32 and time_s is None:
            log.warning("%s: 32-bit timestamps wrap every 67 ms and there is no time_s column to "
                        "count the wraps between exchanges: no clock ratio from successive "
                        "exchanges", args.input)
        successive = successive_ratio(present, choice.bits, missing=missing, pair=pair,
                                      time_s=time_s, window=args.ratio_window)
    out = ranges_from_stamps(present, choice.bits, missing=missing,
                             use_final=args.clock_ratio in ("auto", "final"),
                             fallback_ratio=successive, speed_of_light=c,
                             integer_tof=args.integer_tof)
    ratio_known = np.isfinite(out.responder_ppm)
    n_final = int(has_final.sum())
    n_ratio = int(ratio_known.sum())
    log.info("%s: %d exchanges, %d with the Final (DS-TWR), %d with a clock ratio", args.input,
             n, n_final, n_ratio)
    if n_ratio < n and args.clock_ratio != "none":
        log.warning("%s: %d of %d rows have no clock ratio: ss_twr_cfo_m and responder_ppm left "
                    "empty there", args.input, n - n_ratio, n)

    header = list(table.header)
    new_cols = {
        "ds_twr_m": _fmt(out.ds_twr_m, 6), "ss_twr_m": _fmt(out.ss_twr_m, 6),
        "ss_twr_cfo_m": _fmt(out.ss_twr_cfo_m, 6), "responder_ppm": _fmt(out.responder_ppm, 6),
        "ratio_source": out.ratio_source_labels.tolist(),
    }
    for name in OUTPUT_COLUMNS:
        if name not in header:
            header.append(name)
    pos = {name: header.index(name) for name in OUTPUT_COLUMNS}
    width, orig = len(header), len(table.header)
    long_rows = sum(len(r) > orig for r in table.raw)
    if long_rows:
        log.warning("%s: %d rows have more cells than the header; the cells without a column "
                    "name are not copied", args.input, long_rows)

    def rows():
        for i, raw in enumerate(table.raw):
            row = list(raw[:orig]) + [""] * (width - min(len(raw), orig))
            for name, j in pos.items():
                row[j] = new_cols[name][i]
            yield row

    write_csv(args.output, header, rows())
    return 0
