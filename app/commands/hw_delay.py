"""``uwbc hw-delay``: per-device hardware delays from pairs at laser distances (eq. 9-12)."""

from __future__ import annotations

import argparse
import logging
import math

import numpy as np

from app.core.ranging.constants import DEFAULT_ANTENNA_DELAY_TICKS, SPEED_OF_LIGHT_AIR_M_S
from app.core.ranging.defaults import BiasCoefficients, default_bias
from app.core.files.checks import MAX_RSSI_DBM, MIN_RSSI_DBM
from app.core.ranging.hwdelay import (ANTENNA_DELAY_SPLITS, antenna_delay_ticks, check_pair_row,
                              check_register, estimate_delays)
from app.core.files.ids import check_id
from app.core.ranging.power import check_linear_regime
from app.core.files.tables import Column, format_float, read_csv, write_csv
from app.core.files.textfiles import read_json
from app.errors import InputError, QualityError

log = logging.getLogger(__name__)

DESCRIPTION = """\
Estimate each device's hardware delay X = X_T + X_R [ns] (beyond the antenna delay it is
configured with) from DS-TWR ranges between pairs of devices at laser-measured distances, by
least squares on  measured - true = c (X_a + X_b) / 2  (paper eq. 9-12).

Input columns: a, b, measured_m, true_m and optionally rssi_dbm. With rssi_dbm the shape of
the RSSI bias, a1 tanh(a2 (rssi + a3)), is removed from each row first (a1..a3 of --channel /
--prf, or of --bias-coeffs), so the delays absorb the model's global shift a4. Rows of one
pair at one distance are averaged and weighted by their scatter.

Every delay is identifiable when the pairs connect all devices and contain an odd cycle
(three devices ranging to each other); a bipartite group (e.g. only anchor-tag pairs) leaves
one common value open unless one of its devices is a --reference. Such cases, a
disconnected pair graph and fewer than three devices are errors (exit 2) naming the devices.

A pair whose residual says its laser distance was probably mistyped is named on stderr with
the distance the other pairs predict, and left out of the fit; the exit code stays 0 unless
--strict (then exit 1, after writing the output). The pairs should be recorded in the
linear regime (below -84 dBm at 64 MHz PRF, -86 dBm at 16 MHz): a warning says otherwise.

Output columns: device, delay_ns, std_ns, antenna_delay_ticks, n_partners, reference.
antenna_delay_ticks = round(BASE + X / (2 tick)) with --antenna-delay-split both (the value
written to both TX_ANTD and RX_ANTD, as Decawave's examples do: the DW1000 adds TX_ANTD to TX
stamps and subtracts RX_ANTD from RX stamps, so X shrinks by their sum), or
round(BASE + X / tick) with --antenna-delay-split total; tick = 15.65 ps."""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("hw-delay", help="per-device hardware delays from pairs at known distances",
                       description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("input", metavar="PAIRS.csv", help="pairs CSV: a,b,measured_m,true_m[,rssi_dbm]")
    p.add_argument("-o", "--output", required=True, metavar="OUT.csv", help="delays CSV")
    p.add_argument("--reference", action="append", default=[], metavar="ID=NS",
                   help="a device of known delay X [ns] (repeatable); makes a bipartite group "
                        "identifiable")
    p.add_argument("--channel", type=int, default=5, help="UWB channel of the shipped bias "
                   "shape (default %(default)s)")
    p.add_argument("--prf", type=int, default=64, choices=(16, 64),
                   help="PRF [MHz] of the shipped bias shape and the linear-regime limit "
                        "(default %(default)s)")
    p.add_argument("--bias-coeffs", metavar="COEFFS.json",
                   help="use a1..a3 of this rss-fit result instead of the shipped shape")
    p.add_argument("--no-bias-shape", action="store_true",
                   help="ignore rssi_dbm: do not remove the bias shape")
    p.add_argument("--speed-of-light", type=float, default=SPEED_OF_LIGHT_AIR_M_S, metavar="M_PER_S",
                   help="propagation speed [m/s] (default %(default).0f)")
    p.add_argument("--antenna-delay-base", type=float, default=DEFAULT_ANTENNA_DELAY_TICKS,
                   metavar="TICKS", help="antenna delay the devices were configured with when "
                   "the pairs were recorded (default %(default)g, Decawave's examples)")
    p.add_argument("--antenna-delay-split", choices=ANTENNA_DELAY_SPLITS, default="both",
                   help="both (default): the register value written to TX_ANTD and RX_ANTD "
                        "alike; total: the value is TX_ANTD + RX_ANTD")
    p.add_argument("--sigma-m", type=float, default=0.03, metavar="M",
                   help="scatter of one row when no pair has repeated rows (default %(default)s)")
    p.add_argument("--model-sigma-m", type=float, default=0.005, metavar="M",
                   help="per-pair error averaging cannot remove: laser, antenna orientation, bias "
                        "shape (default %(default)s)")
    p.add_argument("--flag-sigma", type=float, default=4.0, metavar="K",
                   help="flag a pair whose normalised residual exceeds K (default %(default)s)")
    p.add_argument("--strict", action="store_true",
                   help="exit 1 when a pair is flagged or was recorded outside the linear regime")
    p.add_argument("--partial", action="store_true",
                   help="write the identifiable devices and leave the others empty (warning) "
                        "instead of failing on a disconnected or bipartite pair graph")
    p.add_argument("--residuals", metavar="FILE.csv",
                   help="also write each pair distance's mean, residual and flag")
    p.set_defaults(func=run)


def _num(value: float, digits: int) -> str:
    """Fixed-point text without a negative zero; empty for NaN."""
    return format_float(round(value, digits) + 0.0 if math.isfinite(value) else value, digits)


def parse_references(items: list[str]) -> dict[str, float]:
    """``ID=NS`` options to {id: delay_ns}."""
    refs: dict[str, float] = {}
    for item in items:
        dev, sep, value = item.rpartition("=")
        dev = dev.strip()
        try:
            ns = float(value)
        except ValueError:
            ns = float("nan")
        if not sep or not dev or not math.isfinite(ns):
            raise InputError(f"--reference {item!r}: expected ID=NS, e.g. A1=0.25 (delay in ns)")
        if dev in refs:
            raise InputError(f"--reference {dev} given twice")
        refs[dev] = ns
    return refs


def load_shape(path: str) -> BiasCoefficients:
    """a1..a3 (a4 if present) of an rss-fit JSON file."""
    doc = read_json(path, "rss-fit JSON file")
    vals = []
    for key in ("a1", "a2", "a3"):
        v = doc.get(key) if isinstance(doc, dict) else None
        if not isinstance(v, (int, float)) or not math.isfinite(v):
            raise InputError(f"{path}: key '{key}' must be a number (an rss-fit result)")
        vals.append(float(v))
    a4 = doc.get("a4", 0.0)
    return BiasCoefficients(*vals, float(a4) if isinstance(a4, (int, float)) else 0.0)


def run(args: argparse.Namespace) -> int:
    c = float(args.speed_of_light)
    if not (1.0e8 <= c <= 3.0e8):
        raise InputError(f"--speed-of-light {args.speed_of_light}: expected m/s between 1e8 and 3e8")
    for name in ("sigma_m", "model_sigma_m", "flag_sigma"):
        v = getattr(args, name)
        if not (math.isfinite(v) and v > 0):
            raise InputError(f"--{name.replace('_', '-')} {v}: must be a positive number")
    refs = parse_references(args.reference)
    table = read_csv(args.input, [Column("a", "str"), Column("b", "str"), Column("measured_m"),
                                  Column("true_m"), Column("rssi_dbm", required=False)],
                     what="pairs")
    a, b, meas, true = table["a"], table["b"], table["measured_m"], table["true_m"]
    for name, arr in (("measured_m", meas), ("true_m", true)):
        bad = ~np.isfinite(arr) | ((arr <= 0) if name == "true_m" else False)
        if np.any(bad):
            i = int(np.argmax(bad))
            raise InputError(f"{table.where(i, name)}: {table.raw_column(name)[i]!r} is not a "
                             f"{'positive ' if name == 'true_m' else ''}finite distance in metres")
    for i in range(len(table)):
        if not meas[i] > 0:
            raise InputError(f"{table.where(i, 'measured_m')}: {table.raw_column('measured_m')[i]!r} "
                             "is not a positive distance in metres")
        check_pair_row(float(meas[i]), float(true[i]), table.where(i, "measured_m"))
    for name in ("a", "b"):
        for i, v in enumerate(table[name]):
            check_id(v, table.where(i, name))
    same = a == b
    if same.any():
        i = int(np.argmax(same))
        raise InputError(f"{table.where(i, 'b')}: device {a[i]} paired with itself")
    rssi = table["rssi_dbm"] if "rssi_dbm" in table and not args.no_bias_shape else None
    shape = None
    if rssi is not None:
        bad = ~(np.isfinite(rssi) & (rssi >= MIN_RSSI_DBM) & (rssi <= MAX_RSSI_DBM))
        if bad.any():
            i = int(np.argmax(bad))
            raise InputError(f"{table.where(i, 'rssi_dbm')}: {table.raw_column('rssi_dbm')[i]!r} is "
                             f"not an RX level in {MIN_RSSI_DBM:g} ... {MAX_RSSI_DBM:g} dBm")
        shape = load_shape(args.bias_coeffs) if args.bias_coeffs else default_bias(args.channel, args.prf)
        log.info("removing the bias shape a1=%.4f a2=%.4f a3=%.2f before estimating the delays",
                 shape.a1, shape.a2, shape.a3)
    try:
        result = estimate_delays(a, b, meas, true, rssi_dbm=rssi, shape=shape, references=refs,
                                 speed_of_light=c, sigma_m=args.sigma_m,
                                 model_sigma_m=args.model_sigma_m, flag_sigma=args.flag_sigma,
                                 partial=args.partial)
    except InputError as exc:
        raise type(exc)(f"{args.input}: {exc}") from None
    problems = []
    for w in result.warnings:
        log.warning("%s: %s", args.input, w)
    if result.flagged:
        problems.append(f"{len(result.flagged)} pair distance(s) flagged: " + "; ".join(
            f"{p.a}-{p.b} at {p.true_m:g} m (probably {p.expected_true_m:.3f} m)"
            for p in result.flagged))
    if rssi is not None:
        regime = check_linear_regime(rssi, args.prf, what="rows")
        if not regime.ok:
            loud = [f"{p.a}-{p.b} at {p.true_m:g} m" for p in result.pairs
                    if not check_linear_regime(rssi[list(p.rows)], args.prf).ok]
            more = f" and {len(loud) - 5} more" if len(loud) > 5 else ""
            text = f"{regime.message} (pairs {', '.join(loud[:5])}{more})"
            log.warning("%s: %s", args.input, text)
            problems.append(text)
    ticks = antenna_delay_ticks([d.delay_ns for d in result.delays], args.antenna_delay_base,
                                args.antenna_delay_split)
    try:
        check_register(ticks, [d.device for d in result.delays])
    except InputError as exc:
        raise InputError(f"{args.input}: {exc}") from None
    dropped = [w for w in result.warnings if w.startswith("row ")]
    if dropped:
        problems.append(f"{len(dropped)} row(s) left out: " + "; ".join(dropped[:5]))
    rows = [[d.device, _num(d.delay_ns, 4), _num(d.std_ns, 4),
             "" if not math.isfinite(t) else str(int(t)), str(d.n_partners),
             "yes" if d.reference else ""] for d, t in zip(result.delays, ticks)]
    write_csv(args.output, ["device", "delay_ns", "std_ns", "antenna_delay_ticks", "n_partners",
                            "reference"], rows, inputs=[args.input, args.bias_coeffs])
    if args.residuals:
        write_csv(args.residuals, ["a", "b", "true_m", "measured_m", "n", "scatter_m", "residual_m",
                                   "normalised", "expected_true_m", "flagged"],
                  [[p.a, p.b, _num(p.true_m, 4), _num(p.measured_m, 4), str(p.n),
                    _num(p.scatter_m, 4), _num(p.residual_m, 4),
                    _num(p.normalised, 2), _num(p.expected_true_m, 4),
                    "yes" if p.flagged else ""] for p in result.pairs],
                  inputs=[args.input, args.bias_coeffs, args.output])
    log.info("%s: %s", args.input, result.message)
    if args.strict and problems:
        raise QualityError("; ".join(problems))
    return 0
