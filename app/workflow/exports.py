"""The commissioning's files and database records.

Files (in one folder): ``result.json`` (the solve result of INTERFACES), ``anchors.csv``,
``anchors.json``, ``anchors.yaml`` (lps-yaml), ``heatmap.csv``, ``heatmap.png`` (when a
renderer is given), ``ranges.csv`` (the corrected ranges the solve used, readable by
``uwbc solve --tags '*@*'``), ``device_calibration.csv`` and ``pairs.csv``. The database gets
the site (devices with their solved positions, the survey) and the commissioning result.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from app.core.site.flow import DeviceCal, DeviceStatus
from app.core.files.tables import format_float, write_csv
from app.workflow import solver
from app.workflow.ranges import write_pair_ranges_csv

log = logging.getLogger(__name__)

FILES = {
    "result": "result.json", "anchors_csv": "anchors.csv", "anchors_json": "anchors.json",
    "anchors_lps_yaml": "anchors.yaml", "anchors_lps_ids": "anchors_lps_ids.csv",
    "heatmap_csv": "heatmap.csv",
    "heatmap_png": "heatmap.png", "ranges": "ranges.csv",
    "device_calibration": "device_calibration.csv", "pairs": "pairs.csv",
}


def write_calibration_csv(path: Path, cals: Mapping[str, DeviceCal]) -> None:
    """``device,delay_ns,std_ns,source,clock_ppm,clock_kind`` per ranging device."""
    rows = [[c.id, format_float(c.delay_ns, 4), format_float(c.std_ns, 4), c.source,
             "" if c.clock_ppm is None else format_float(c.clock_ppm, 4), c.clock_kind]
            for c in cals.values()]
    write_csv(path, ["device", "delay_ns", "std_ns", "source", "clock_ppm", "clock_kind"], rows)


def write_pairs_csv(path: Path, pairs: Sequence, delays) -> None:
    """``a,b,measured_m,true_m,rssi_dbm`` of every pair exchange (``uwbc hw-delay`` input).

    Without pairs (every delay came from the database) the file has the header only, and
    the commissioning says so (:func:`pairs_note`)."""
    rows = []
    for p in pairs:
        for m, r in zip(p.measured_m, p.rssi_dbm):
            rows.append([p.a, p.b, format_float(m, 4), format_float(p.true_m, 4), format_float(r, 2)])
    write_csv(path, ["a", "b", "measured_m", "true_m", "rssi_dbm"], rows)


def write_all(out: Path, result, m: solver.Map, *, data=None, renderer=None, pairs=(),
              delays=None, calibrations: Mapping[str, DeviceCal] | None = None,
              which: Sequence[str] | None = None, extra: dict | None = None) -> dict[str, Path]:
    """Write the commissioning's files into ``out``; returns {kind: path} of those written.

    ``extra``: more top-level entries of result.json (e.g. the acceptance verdict)."""
    out = Path(out)
    want = set(which or FILES)
    files: dict[str, Path] = {}

    def path(kind: str) -> Path | None:
        if kind not in want:
            return None
        files[kind] = out / FILES[kind]
        return files[kind]

    extra = {"heatmap": {"z_m": m.z_m, "worst_sigma3_m": _finite(m.worst_sigma3_m),
                         "covered": m.covered}, **(extra or {})}
    if (p := path("result")) is not None:
        solver.write_result(p, result, extra)
    if (p := path("anchors_csv")) is not None:
        solver.write_anchors_csv(p, result)
    if (p := path("anchors_json")) is not None:
        solver.write_anchors_json(p, result)
    if (p := path("anchors_lps_yaml")) is not None:
        ids = solver.write_anchors_lps_yaml(p, result)
        files["anchors_lps_ids"] = out / FILES["anchors_lps_ids"]  # the numbers' labels
        solver.write_lps_ids_csv(files["anchors_lps_ids"], ids)
    if (p := path("heatmap_csv")) is not None:
        solver.write_heatmap_csv(p, m)
    if renderer is not None and (p := path("heatmap_png")) is not None:
        solver.render_heatmap_png(p, m, result.relative, renderer)
    else:
        files.pop("heatmap_png", None)
    if data is not None and (p := path("ranges")) is not None:
        write_pair_ranges_csv(p, data)
    else:
        files.pop("ranges", None)
    if calibrations and (p := path("device_calibration")) is not None:
        write_calibration_csv(p, calibrations)
    else:
        files.pop("device_calibration", None)
    if (p := path("pairs")) is not None:
        write_pairs_csv(p, pairs, delays)  # header only: no pair was measured
    return files


def pairs_note(pairs: Sequence) -> str:
    """A note for the technician when no hardware-delay pair was measured ("" otherwise)."""
    if pairs:
        return ""
    return ("no hardware-delay pairs were measured (every delay came from the calibration "
            "database): pairs.csv has the header only")


def save_to_store(store, site, result, survey_check, devices: Sequence[DeviceStatus],
                  session: int | None) -> None:
    """The site with its solved positions and survey, and the result, into the database."""
    eui = {d.id: d.eui64 for d in devices if d.eui64}
    usb = {d.id for d in devices if d.usb}
    solved = {d: result.positions_m[k] for k, d in enumerate(result.ids)}
    anchors = []
    for d in site.devices:
        item = {"id": d.id, "role": d.role, "usb": d.id in usb}
        if d.id in eui:
            item["eui64"] = eui[d.id]
        if d.id in solved and d.role == "anchor":
            item["position"] = [float(v) for v in solved[d.id]]
        anchors.append(item)
    survey_rows = None
    sv = survey_check.survey
    if sv is not None:
        survey_rows = [{"id": i, "x": _opt(p[0]), "y": _opt(p[1]), "z": _opt(p[2]), "std_m": _opt(s)}
                       for i, p, s in zip(sv.ids, sv.xyz_m, sv.std_m)]
    cfg = {"channel": site.uwb.channel, "prf_mhz": site.uwb.prf_mhz, "preamble": site.uwb.preamble,
           "data_rate_kbps": site.uwb.data_rate_kbps}
    store.save_site(site.name, anchors=anchors, survey=survey_rows, uwb_config=cfg)
    store.save_commissioning(site.name, solver.result_document(result), session=session)


def _opt(v) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


def _finite(v) -> float | None:
    v = float(v)
    return v if np.isfinite(v) else None
