"""What the customer report says (``report.pdf``), gathered without Qt.

:func:`content` collects the site, the date, the technician, the devices with their
calibrations, the anchors with their 3-sigma, the rejected ranges, the verification points,
the warnings and the verdict into a :class:`ReportContent` of plain strings; the PDF itself
is drawn by ``app.gui.report.write_pdf`` (Qt), passed in by the caller like the heatmap
renderer.
"""

from __future__ import annotations

import datetime as _dt
import math
from dataclasses import dataclass, field

import numpy as np

from app.core.site.flow import MIN_VERIFIED_SHARE


@dataclass(frozen=True)
class Table:
    """A titled table of text cells."""

    title: str
    header: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]
    note: str = ""


@dataclass(frozen=True)
class ReportContent:
    """Everything report.pdf shows, as text; ``accepted`` is the verdict."""

    site: str
    date: str
    technician: str
    accepted: bool
    verdict: tuple[str, ...]
    summary: tuple[str, ...]
    tables: tuple[Table, ...]
    warnings: tuple[str, ...]
    heatmap_png: str | None = None
    floor_plan: str | None = None
    extra: dict = field(default_factory=dict)


def _f(v, digits: int = 3) -> str:
    try:
        v = float(v)
    except (TypeError, ValueError):
        return ""
    return f"{v:.{digits}f}" if math.isfinite(v) else ""


def content(*, site: str, technician: str, result, heatmap, devices=(), calibrations=None,
            acceptance=None, verification=None, warnings=(), max_sigma3_m=None,
            heatmap_png=None, floor_plan=None, now: _dt.datetime | None = None) -> ReportContent:
    """The report of one commissioning (see module docstring)."""
    now = now or _dt.datetime.now().astimezone()
    cals = calibrations or {}
    dev_rows = []
    for d in devices:
        c = cals.get(d.id)
        delay = f"{c.delay_ns:+.3f} ± {c.std_ns:.3f} ({c.source})" if c is not None else "—"
        clock = _f(c.clock_ppm, 2) if c is not None and c.clock_ppm is not None else ""
        dev_rows.append((d.id, d.role, d.eui64, d.board, d.firmware, delay, clock))
    anchors = []
    for k, (d, r) in enumerate(zip(result.ids, result.roles)):
        if r != "anchor":
            continue
        s3 = 3.0 * np.sqrt(np.clip(np.diag(result.marginals_m2[k]), 0, None))
        p = result.positions_m[k]
        anchors.append((d, *(_f(v) for v in p), *(_f(v) for v in s3),
                        "yes" if result.surveyed[k] else ""))
    anchors.sort(key=lambda row: row[0])
    outliers = tuple((f"{o.from_id} – {o.to_id}", _f(o.range_m), _f(o.residual_m),
                      f"{o.normalised:+.1f}") for o in result.outliers if o.coord is None)
    tables = [
        Table("Devices and their calibration", ("id", "role", "EUI-64", "board", "firmware",
                                                "hardware delay [ns]", "clock [ppm]"),
              tuple(dev_rows)),
        Table("Anchor positions", ("id", "x [m]", "y [m]", "z [m]", "3σ x", "3σ y", "3σ z",
                                   "surveyed"), tuple(anchors),
              "3σ: three standard deviations of each coordinate [m] (99.7 % per axis)."),
        Table("Rejected ranges (NLOS or reflections)", ("link", "range [m]", "residual [m]",
                                                         "normalised"), outliers,
              "" if outliers else "No range was rejected."),
    ]
    verdict, accepted = [], True
    if acceptance is not None:
        if acceptance.ok:
            verdict.append("The survey agrees with the ranges: " + "; ".join(acceptance.notes))
        else:
            accepted = False
            verdict += ["The survey contradicts the ranges:"] + list(acceptance.messages)
    else:
        accepted = False
        verdict.append("The survey was not checked against the ranges.")
    if verification:
        ok = sum(c.passed for c in verification)
        share = ok / len(verification)
        rows = tuple((c.id, *(_f(v) for v in c.truth_m), *(_f(v) for v in c.measured_m),
                      _f(c.error_h_m), _f(c.error_3d_m), _f(c.sigma3_h_m),
                      "pass" if c.passed else "FAIL") for c in verification)
        tables.append(Table("Verification points (tag on tape-measured points)",
                            ("id", "x", "y", "z", "meas. x", "meas. y", "meas. z", "err. horiz.",
                             "err. 3-D", "pred. 3σ horiz.", "verdict"), rows,
                            "Errors and predicted 3σ in metres; the tag was located with the "
                            "anchors' uncertainty (eq. 17)."))
        line = (f"{ok} of {len(verification)} verification points ({100 * share:.0f} %) lie "
                f"within their predicted 3σ (at least {100 * MIN_VERIFIED_SHARE:.0f} % needed).")
        verdict.append(line)
        if share < MIN_VERIFIED_SHARE:
            accepted = False
    else:
        verdict.append("No verification points were measured.")
    worst = heatmap.worst_sigma3_m if heatmap is not None else math.nan
    if max_sigma3_m is not None and not worst <= max_sigma3_m:
        accepted = False
        verdict.append(f"The worst covered 3σ error {worst:.3f} m exceeds the "
                       f"{max_sigma3_m:.3f} m asked for.")
    summary = [f"{len(anchors)} anchors located in the "
               f"{'relative' if result.relative else 'survey'} frame; range sigma "
               f"{result.sigma_uwb_m * 100:.1f} cm; {len(outliers)} range(s) rejected."]
    if heatmap is not None:
        summary.append(f"Predicted tag error (3σ, horizontal) {_f(np.nanmin(heatmap.sigma3_m))} "
                       f"… {_f(worst)} m over {100 * heatmap.covered:.0f} % of the floor at "
                       f"{heatmap.z_m:.2f} m height.")
    return ReportContent(site=site, date=now.strftime("%Y-%m-%d %H:%M %Z").strip(),
                         technician=technician or "not given", accepted=accepted,
                         verdict=tuple(verdict), summary=tuple(summary), tables=tuple(tables),
                         warnings=tuple(dict.fromkeys(warnings)),
                         heatmap_png=None if heatmap_png is None else str(heatmap_png),
                         floor_plan=None if floor_plan is None else str(floor_plan))


def from_run(run, result, heatmap, png) -> ReportContent:
    """The report of one ``uwbc commission`` run (app.workflow.commission)."""
    s = run.session
    return content(site=run.site.name, technician=run.opts.technician, result=result,
                   heatmap=heatmap, devices=s.devices, calibrations=s.calibrations,
                   acceptance=s.acceptance, verification=run.report.verification,
                   warnings=run.report.warnings, max_sigma3_m=run.opts.max_sigma3_m,
                   heatmap_png=png)
