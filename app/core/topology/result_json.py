"""Result JSON of ``uwbc solve`` (INTERFACES.md), read by ``heatmap`` and ``export``.

Required keys: devices (id, role, position, covariance, surveyed), outliers (from, to,
range_m, residual_m), sigma_uwb_m, warnings. Added keys: relative, frame, per-device sigmas,
3-sigma ellipsoid axes and residual statistics, anchor_ids with the joint anchor_covariance
(needed by eq. 17 and 18), survey_outliers, chi2, dof, iterations, the options used.
NaN is written as null.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from app.core.topology import geometry as geo
from app.core.files.outputs import write_text
from app.core.topology.result_schema import check_result_document, pack_matrix, unpack_matrix
from app.core.files.textfiles import parse_json, read_json
from app.core.topology.pipeline import Outlier, TopologyResult
from app.errors import InputError

FORMAT = "uwbc-topology"
#: Version written: 1 with every matrix as nested lists, 2 when the anchor covariance is
#: packed (:data:`PACK_ABOVE`); the reader (app.core.topology.result_schema) takes both.
VERSION = 1
PACKED_VERSION = 2
#: A joint anchor covariance with more entries than this is written packed (base64 of its
#: little-endian float64 values, :func:`app.core.topology.result_schema.pack_matrix`): 3 MB instead
#: of 8 MB of text for 200 anchors, written in milliseconds instead of half a second.
PACK_ABOVE = 150 * 150


def _clean(v):
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if isinstance(v, np.ndarray):
        if v.dtype.kind == "f" and np.isfinite(v).all():
            return v.tolist()          # all finite: no element needs a look (big matrices)
        return _clean(v.tolist())
    if isinstance(v, (np.floating, float)):
        f = float(v)
        return f if math.isfinite(f) else None
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, np.bool_):
        return bool(v)
    return v


def result_to_dict(res: TopologyResult) -> dict:
    """The JSON document of a result (plain Python types)."""
    lengths, dirs = geo.ellipsoid_axes(res.marginals_m2) if len(res.ids) else ([], [])
    devices = []
    for k, d in enumerate(res.ids):
        c = res.marginals_m2[k]
        stats = res.per_device.get(d, {})
        devices.append({
            "id": d, "role": res.roles[k], "position": res.positions_m[k],
            "covariance": c, "surveyed": bool(res.surveyed[k]),
            "sigma_m": np.sqrt(np.clip(np.diag(c), 0, None)),
            "ellipsoid_3sigma": {"semi_axes_m": lengths[k], "axes": dirs[k].T},
            **stats,
        })
    ranges = [o for o in res.outliers if o.coord is None]
    survey = [o for o in res.outliers if o.coord is not None]
    doc = {
        "format": FORMAT, "version": VERSION,
        "devices": devices,
        "outliers": [{"from": o.from_id, "to": o.to_id, "range_m": o.range_m,
                      "residual_m": o.residual_m, "normalised_residual": o.normalised,
                      "rows": o.rows} for o in ranges],
        "survey_outliers": [{"id": o.from_id, "coord": o.coord, "surveyed_m": o.range_m,
                             "residual_m": o.residual_m, "normalised_residual": o.normalised}
                            for o in survey],
        "sigma_uwb_m": res.sigma_uwb_m,
        "sigma_uwb_estimated": res.sigma_estimated,
        "link_sigma_m": res.link_sigma_m,
        "row_sigma_m": res.row_sigma_m,
        "warnings": list(res.warnings),
        "relative": res.relative,
        "frame": res.frame,
        "success": res.success,
        "message": res.message,
        "range_offset_m": res.range_offset_m,
        "range_offset_std_m": res.range_offset_std_m,
        **({"device_offsets": res.device_offsets.as_dict()}
           if res.device_offsets is not None else {}),
        "chi2": res.chi2, "dof": res.dof, "iterations": res.iterations, "rounds": res.rounds,
        "mirror_delta_chi2": res.mirror_delta_chi2,
        "max_range_m": res.max_range_m,
        "unlocated": list(res.unlocated),
        "anchor_ids": list(res.anchor_ids),
        "anchor_covariance": res.anchor_cov_m2,
        "options": res.options,
    }
    packed = res.anchor_cov_m2.size > PACK_ABOVE and np.isfinite(res.anchor_cov_m2).all()
    if packed:
        doc["version"] = PACKED_VERSION
        doc["anchor_covariance"] = pack_matrix(res.anchor_cov_m2)
    return _clean(doc)


def write_result(path: str | os.PathLike[str], res: TopologyResult, *, inputs=()) -> None:
    """Write the result JSON atomically (temporary file, then rename); never onto ``inputs``."""
    write_json(path, result_to_dict(res), inputs=inputs)


#: Keys whose nested lists are written one row per line, not one number per line.
COMPACT_KEYS = ("anchor_covariance",)


def json_text(doc: dict) -> str:
    """The JSON text of a document: indented, except the big matrices of COMPACT_KEYS (one
    row per line: a 600 x 600 anchor covariance pretty-printed one number per line takes
    seconds and 20 MB). The same JSON value either way."""
    big = {k: doc[k] for k in COMPACT_KEYS if isinstance(doc.get(k), list) and doc[k]}
    if not big:
        return json.dumps(doc, indent=1, allow_nan=False) + "\n"
    rest = {k: v for k, v in doc.items() if k not in big}
    text = json.dumps(rest, indent=1, allow_nan=False)
    parts = []
    for k, rows in big.items():
        parts.append(f" {json.dumps(k)}: [\n  {_rows_text(rows)}\n ]")
    head = text[:-2] + ",\n" if rest else "{\n"
    return head + ",\n".join(parts) + "\n}\n"


def _rows_text(rows: list) -> str:
    """Rows of a matrix, one per line; plain finite floats with 15 significant digits
    (C formatting, three times faster than json's repr; 1e-15 relative)."""
    try:
        a = np.asarray(rows, dtype=float)
    except (TypeError, ValueError):
        a = None
    if a is None or a.ndim != 2 or not np.isfinite(a).all():
        return ",\n  ".join(json.dumps(r, allow_nan=False, separators=(",", ":"))
                            for r in rows)
    fmt = "[" + ",".join(["%.15g"] * a.shape[1]) + "]"
    return ",\n  ".join(fmt % tuple(r) for r in a.tolist())


def write_json(path: str | os.PathLike[str], doc: dict, *, inputs=()) -> None:
    """Write a JSON document atomically (:func:`app.core.files.outputs.write_text`), the big
    matrices one row per line (:func:`json_text`)."""
    write_text(path, json_text(doc), inputs=inputs, what="JSON output")


def _num(v, where: str) -> float:
    if v is None:
        return float("nan")
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise InputError(f"{where}: {v!r} is not a number")
    return float(v)


def _matrix(v, shape, where: str) -> np.ndarray:
    try:
        a = np.array([[_num(x, where) for x in row] for row in v], dtype=float)
    except TypeError:
        raise InputError(f"{where}: not a {shape[0]} x {shape[1]} matrix") from None
    if a.shape != shape:
        raise InputError(f"{where}: not a {shape[0]} x {shape[1]} matrix")
    return a


def result_from_dict(doc: dict, source: str = "<result>") -> TopologyResult:
    """Parse a result document; InputError names the file and the bad key."""
    check_result_document(doc, source)  # the schema first: below, every value is usable
    if not isinstance(doc, dict):
        raise InputError(f"{source}: not a result file (expected a JSON object)")
    devs = doc.get("devices")
    if not isinstance(devs, list) or not devs:
        raise InputError(f"{source}: key 'devices' is missing or empty")
    ids, roles, pos, cov, surveyed, per = [], [], [], [], [], {}
    for k, d in enumerate(devs):
        where = f"{source}: devices[{k}]"
        if not isinstance(d, dict):
            raise InputError(f"{where}: not an object")
        for key in ("id", "role", "position", "covariance"):
            if key not in d:
                raise InputError(f"{where}: key '{key}' is missing")
        if d["role"] not in ("anchor", "tag"):
            raise InputError(f"{where}: role must be 'anchor' or 'tag', not {d['role']!r}")
        p = d["position"]
        if not isinstance(p, list) or len(p) != 3:
            raise InputError(f"{where}: 'position' must be [x, y, z]")
        ids.append(str(d["id"]))
        roles.append(d["role"])
        pos.append([_num(x, f"{where}, position") for x in p])
        cov.append(_matrix(d["covariance"], (3, 3), f"{where}, covariance"))
        surveyed.append(bool(d.get("surveyed", False)))
        per[ids[-1]] = {k2: d[k2] for k2 in ("ranges", "rejected", "rms_normalised_residual")
                        if k2 in d}
    if len(set(ids)) != len(ids):
        raise InputError(f"{source}: a device id appears twice in 'devices'")
    pos_a = np.array(pos)
    if not np.all(np.isfinite(pos_a)):
        raise InputError(f"{source}: a device has no position (null)")
    sigma = _num(doc.get("sigma_uwb_m"), f"{source}: sigma_uwb_m")
    anchors = tuple(i for i, r in zip(ids, roles) if r == "anchor")
    a_ids = tuple(doc.get("anchor_ids") or anchors)
    if set(a_ids) != set(anchors):
        raise InputError(f"{source}: 'anchor_ids' does not match the anchors in 'devices'")
    na = len(a_ids)
    if isinstance(doc.get("anchor_covariance"), dict):
        a_cov = unpack_matrix(doc["anchor_covariance"], 3 * na, f"{source}: anchor_covariance")
    elif doc.get("anchor_covariance") is not None:
        a_cov = _matrix(doc["anchor_covariance"], (3 * na, 3 * na), f"{source}: anchor_covariance")
    else:
        # only per-device blocks known: cross-covariances taken as zero
        a_cov = np.zeros((3 * na, 3 * na))
        for k, a in enumerate(a_ids):
            a_cov[3 * k:3 * k + 3, 3 * k:3 * k + 3] = cov[ids.index(a)]
    outs = []
    for k, o in enumerate(doc.get("outliers") or []):
        try:
            outs.append(Outlier(from_id=str(o["from"]), to_id=str(o["to"]),
                                range_m=_num(o["range_m"], source),
                                residual_m=_num(o["residual_m"], source),
                                normalised=_num(o.get("normalised_residual"), source),
                                rows=int(o.get("rows", 1))))
        except (KeyError, TypeError):
            raise InputError(f"{source}: outliers[{k}] needs from, to, range_m, residual_m") from None
    for o in doc.get("survey_outliers") or []:
        outs.append(Outlier(from_id=str(o.get("id")), to_id="survey",
                            range_m=_num(o.get("surveyed_m"), source),
                            residual_m=_num(o.get("residual_m"), source),
                            normalised=_num(o.get("normalised_residual"), source),
                            coord=str(o.get("coord"))))
    return TopologyResult(
        ids=tuple(ids), roles=tuple(roles), surveyed=tuple(surveyed), positions_m=pos_a,
        marginals_m2=np.array(cov), anchor_ids=a_ids, anchor_cov_m2=a_cov,
        outliers=tuple(outs), sigma_uwb_m=sigma,
        sigma_estimated=bool(doc.get("sigma_uwb_estimated", False)),
        warnings=tuple(str(w) for w in doc.get("warnings") or []),
        relative=bool(doc.get("relative", False)), frame=str(doc.get("frame", "")),
        success=bool(doc.get("success", True)), message=str(doc.get("message", "")),
        chi2=_num(doc.get("chi2"), source), dof=int(doc.get("dof") or 0),
        iterations=int(doc.get("iterations") or 0), rounds=int(doc.get("rounds") or 0),
        range_offset_m=_num(doc.get("range_offset_m", 0.0), source),
        range_offset_std_m=_num(doc.get("range_offset_std_m", 0.0), source),
        mirror_delta_chi2=_num(doc.get("mirror_delta_chi2"), source),
        link_sigma_m=_num(doc.get("link_sigma_m"), source),
        row_sigma_m=_num(doc.get("row_sigma_m"), source),
        max_range_m=_num(doc.get("max_range_m"), source),
        unlocated=tuple(doc.get("unlocated") or ()), per_device=per,
        options=dict(doc.get("options") or {}))


def read_result(path: str | os.PathLike[str]) -> TopologyResult:
    """Read a result JSON file (see :func:`result_from_dict`)."""
    p = Path(path)
    doc = read_json(p, "result JSON file")
    return result_from_dict(doc, source=str(p))


def result_to_json(res: TopologyResult) -> str:
    """The result document as JSON text (strict JSON, NaN as null)."""
    return json.dumps(result_to_dict(res), indent=1, allow_nan=False)


def result_from_json(text: str, source: str = "<result>") -> TopologyResult:
    """Parse result JSON text (see :func:`result_from_dict`)."""
    doc = parse_json(text, source)
    return result_from_dict(doc, source=source)
