"""``uwbc rss-fit``: fit the RSSI-to-bias model of paper eq. 8 to measured samples."""

from __future__ import annotations

import argparse
import json
import logging
import math
from pathlib import Path

import numpy as np

from app.core.ranging.bias import LOSSES, fit_bias
from app.core.files.checks import MAX_RSSI_DBM, MIN_RSSI_DBM
from app.core.ranging.defaults import default_bias
from app.core.ranging.hwdelay import check_pair_row
from app.core.files.outputs import write_text
from app.core.files.tables import Column, format_float, read_csv, write_csv
from app.errors import InputError, QualityError

log = logging.getLogger(__name__)

DESCRIPTION = """\
Fit bias = measured - true = a1 tanh(a2 (rssi + a3)) + a4 [m] (paper eq. 8) to samples
(columns rssi_dbm, measured_m, true_m; rssi_dbm the RX level, DW1000 manual 4.7).

The fit is robust (soft_l1 loss by default, scale --f-scale-m) and bounded (a2 > 0, a3 in
30..130 dB, |a1| <= 2 m, |a4| <= 3 m); it starts from the shipped shape of --channel /
--prf and from two starts centred in the data, and keeps the best. Output JSON: a1 [m],
a2 [1/dB], a3 [dB], a4 [m], rms_m (root mean square residual), n, plus std (standard
deviations of a1..a4), the configuration, the loss and the solver's message.
a1..a3 are shared by devices of one UWB configuration; a4 is device-specific and is what the
hardware-delay calibration absorbs (uwbc hw-delay --bias-coeffs uses a1..a3 of this file)."""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("rss-fit", help="fit the RSSI-to-bias model (eq. 8)", description=DESCRIPTION,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("input", metavar="SAMPLES.csv", help="samples CSV: rssi_dbm,measured_m,true_m")
    p.add_argument("-o", "--output", required=True, metavar="COEFFS.json", help="coefficients JSON")
    p.add_argument("--channel", type=int, default=5, help="UWB channel of the starting shape "
                   "(default %(default)s)")
    p.add_argument("--prf", type=int, default=64, choices=(16, 64),
                   help="PRF [MHz] of the starting shape (default %(default)s)")
    p.add_argument("--fix-shape", action="store_true",
                   help="keep the shipped a1..a3 and fit only a4 (median of the residual)")
    p.add_argument("--loss", choices=LOSSES, default="soft_l1",
                   help="robust loss (default %(default)s; linear = ordinary least squares)")
    p.add_argument("--f-scale-m", type=float, default=0.05, metavar="M",
                   help="residual scale [m] where the robust loss starts to bend (default %(default)s)")
    p.add_argument("--residuals", metavar="FILE.csv",
                   help="also write each sample's error, modelled bias and residual [m]")
    p.add_argument("--max-rms-m", type=float, metavar="M",
                   help="quality check: exit 1 (after writing) if the rms residual exceeds M")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if not (math.isfinite(args.f_scale_m) and args.f_scale_m > 0):
        raise InputError(f"--f-scale-m {args.f_scale_m}: must be a positive number of metres")
    table = read_csv(args.input, [Column("rssi_dbm"), Column("measured_m"), Column("true_m")],
                     what="samples")
    for name in ("rssi_dbm", "measured_m", "true_m"):
        bad = ~np.isfinite(table[name])
        if bad.any():
            i = int(np.argmax(bad))
            raise InputError(f"{table.where(i, name)}: {table.raw_column(name)[i]!r} is not a finite number")
    rssi = table["rssi_dbm"]
    bad = (rssi < MIN_RSSI_DBM) | (rssi > MAX_RSSI_DBM)
    if bad.any():
        i = int(np.argmax(bad))
        raise InputError(f"{table.where(i, 'rssi_dbm')}: {table.raw_column('rssi_dbm')[i]!r} is not "
                         f"an RX level in {MIN_RSSI_DBM:g} ... {MAX_RSSI_DBM:g} dBm")
    for i in range(len(table)):
        if not table["measured_m"][i] > 0:
            raise InputError(f"{table.where(i, 'measured_m')}: {table.raw_column('measured_m')[i]!r} "
                             "is not a positive distance in metres")
        check_pair_row(float(table["measured_m"][i]), float(table["true_m"][i]),
                       table.where(i, "measured_m"))
    start = default_bias(args.channel, args.prf)
    error = table["measured_m"] - table["true_m"]
    try:
        fit = fit_bias(table["rssi_dbm"], error, start=start, fix_shape=args.fix_shape,
                       loss=args.loss, f_scale_m=args.f_scale_m)
    except InputError as exc:
        raise InputError(f"{args.input}: {exc}") from None
    if not all(math.isfinite(v) for v in fit.std):
        undetermined = ", ".join(k for k, v in zip(("a1", "a2", "a3", "a4"), fit.std)
                                 if not math.isfinite(v))
        if args.fix_shape:
            raise InputError(f"{args.input}: {fit.n} sample: at least 2 are needed for the "
                             f"uncertainty of a4")
        raise InputError(f"{args.input}: the samples do not determine {undetermined} (the fit's "
                         f"uncertainty is undefined: too few distinct RX levels inside the model's "
                         f"slope); record at more distances or TX powers, or fit the offset only "
                         f"(--fix-shape)")
    doc = fit.as_dict()
    doc.update({"channel": args.channel, "prf_mhz": args.prf, "loss": args.loss,
                "fix_shape": bool(args.fix_shape),
                "rssi_range_dbm": [float(table["rssi_dbm"].min()), float(table["rssi_dbm"].max())]})
    out = Path(args.output)
    write_text(out, json.dumps(doc, indent=2, allow_nan=False) + "\n", inputs=[args.input, args.residuals],
               what="coefficients output")
    if args.residuals:
        model = error - fit.residuals_m
        write_csv(args.residuals, ["rssi_dbm", "error_m", "bias_m", "residual_m"],
                  ([format_float(r, 2), format_float(e, 4), format_float(b, 4), format_float(x, 4)]
                   for r, e, b, x in zip(table["rssi_dbm"], error, model, fit.residuals_m)),
                  inputs=[args.input, out])
    c = fit.coefficients
    log.info("%s: a1=%.4f a2=%.4f a3=%.2f a4=%.4f rms %.4f m over %d samples (%s)", args.input,
             c.a1, c.a2, c.a3, c.a4, fit.rms_m, fit.n, fit.message)
    if not fit.success:
        log.warning("%s: the fit did not converge: %s", args.input, fit.message)
    if args.max_rms_m is not None and fit.rms_m > args.max_rms_m:
        raise QualityError(f"rms residual {fit.rms_m:.4f} m exceeds --max-rms-m {args.max_rms_m:g}")
    return 0
