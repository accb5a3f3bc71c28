"""The schema of the result JSON (``uwbc solve``), checked before anything reads it.

:func:`check_result_document` refuses, with one line naming the file and key, every value
the readers (export, heatmap, the wizard) could not use: wrong types of optional keys, ids
outside the id charset, non-finite or absurd numbers, covariances that are not symmetric
positive semi-definite (a 1e308 entry made an SVD spin for minutes). The core trusts a
document that passed.
"""

from __future__ import annotations

import base64
from typing import Any

import numpy as np

from app.core.files import checks as ck
from app.core.files.ids import check_id
from app.errors import InputError

FORMAT = "uwbc-topology"
#: Newest result version this reader understands (2: the anchor covariance may be packed).
VERSION = 2
#: The encoding of a packed matrix (:func:`pack_matrix`).
PACKED_ENCODING = "float64-le-base64"
#: Most devices one result may hold (the joint anchor covariance is 3n x 3n).
MAX_DEVICES = 1000
#: Largest variance any covariance entry may have [m^2] (a 1 km standard deviation).
MAX_VARIANCE_M2 = 1e6
#: Largest sigma_uwb_m a result may state [m].
MAX_SIGMA_UWB_M = 10.0

_D = ck.MAX_DISTANCE_M


def pack_matrix(a: np.ndarray) -> dict:
    """A matrix as ``{"encoding": "float64-le-base64", "shape": [rows, cols], "data": ..}``:
    its values row by row as little-endian float64, base64 (exact; written in milliseconds)."""
    a = np.ascontiguousarray(a, dtype="<f8")
    return {"encoding": PACKED_ENCODING, "shape": list(a.shape),
            "data": base64.b64encode(a.tobytes()).decode("ascii")}


def unpack_matrix(value: Any, n: int, where: str) -> np.ndarray:
    """The n x n matrix of a :func:`pack_matrix` object; InputError (one line, ``where``)
    for a wrong encoding, shape or length, or a value that is not finite."""
    ck.mapping(value, where)
    if value.get("encoding") != PACKED_ENCODING:
        raise InputError(f"{where}.encoding: must be {PACKED_ENCODING!r}, got "
                         f"{ck.shown(value.get('encoding'))}")
    if value.get("shape") != [n, n]:
        raise InputError(f"{where}.shape: expected [{n}, {n}], got {ck.shown(value.get('shape'))}")
    text = value.get("data")
    if not isinstance(text, str) or len(text) != 4 * ((8 * n * n + 2) // 3):
        raise InputError(f"{where}.data: expected the base64 text of {n} x {n} float64 values")
    try:
        raw = base64.b64decode(text.encode("ascii"), validate=True)
    except (ValueError, UnicodeEncodeError):
        raise InputError(f"{where}.data: not base64 text") from None
    a = np.frombuffer(raw, dtype="<f8").astype(float).reshape(n, n)
    if not np.isfinite(a).all():
        i, j = np.unravel_index(int(np.argmin(np.isfinite(a))), a.shape)
        raise InputError(f"{where}[{i}][{j}]: not a finite number")
    return a


def _device(d: Any, k: int, source: str) -> tuple[str, str]:
    where = f"{source}: devices[{k}]"
    ck.mapping(d, where)
    for key in ("id", "role", "position", "covariance"):
        if key not in d:
            raise InputError(f"{where}: key '{key}' is missing")
    dev_id = check_id(d["id"], f"{where}.id")
    if d["role"] not in ("anchor", "tag"):
        raise InputError(f"{where}: role must be 'anchor' or 'tag', not {ck.shown(d['role'])}")
    pos = d["position"]
    if not isinstance(pos, list) or len(pos) != 3:
        raise InputError(f"{where}.position: must be [x, y, z], got {ck.shown(pos)}")
    if any(x is None for x in pos):
        raise InputError(f"{where}.position: a device has no position (null)")
    for i, x in enumerate(pos):
        ck.number(x, f"{where}.position[{i}]", lo=-_D, hi=_D)
    ck.covariance(d["covariance"], 3, f"{where}.covariance", max_var=MAX_VARIANCE_M2)
    ck.boolean(d.get("surveyed"), f"{where}.surveyed", null=True)
    for key in ("ranges", "rejected"):
        ck.integer(d.get(key), f"{where}.{key}", lo=0, null=True)
    ck.number(d.get("rms_normalised_residual"), f"{where}.rms_normalised_residual", lo=0,
              null=True)
    return dev_id, d["role"]


def _outliers(doc: dict, source: str) -> None:
    for k, o in enumerate(ck.array(doc.get("outliers"), f"{source}: outliers", null=True)):
        where = f"{source}: outliers[{k}]"
        ck.mapping(o, where)
        for key in ("from", "to", "range_m", "residual_m"):
            if key not in o:
                raise InputError(f"{where}: needs from, to, range_m, residual_m ('{key}' missing)")
        check_id(o["from"], f"{where}.from")
        check_id(o["to"], f"{where}.to")
        ck.number(o["range_m"], f"{where}.range_m", lo=-_D, hi=_D)
        ck.number(o["residual_m"], f"{where}.residual_m", lo=-_D, hi=_D)
        ck.number(o.get("normalised_residual"), f"{where}.normalised_residual", null=True)
        ck.integer(o.get("rows", 1), f"{where}.rows", lo=1, hi=2**31)
    for k, o in enumerate(ck.array(doc.get("survey_outliers"), f"{source}: survey_outliers",
                                   null=True)):
        where = f"{source}: survey_outliers[{k}]"
        ck.mapping(o, where)
        check_id(o.get("id"), f"{where}.id")
        if o.get("coord") not in ("x", "y", "z"):
            raise InputError(f"{where}.coord: must be 'x', 'y' or 'z', not {ck.shown(o.get('coord'))}")
        ck.number(o.get("surveyed_m"), f"{where}.surveyed_m", lo=-_D, hi=_D)
        ck.number(o.get("residual_m"), f"{where}.residual_m", lo=-_D, hi=_D)
        ck.number(o.get("normalised_residual"), f"{where}.normalised_residual", null=True)


def check_result_document(doc: Any, source: str = "<result>") -> None:
    """Raise InputError (one line: file and key) unless ``doc`` is a usable result document."""
    if not isinstance(doc, dict):
        raise InputError(f"{source}: not a result file (expected a JSON object)")
    if "format" in doc and doc["format"] != FORMAT:
        raise InputError(f"{source}: format {ck.shown(doc['format'])} is not a {FORMAT} result")
    version = ck.integer(doc.get("version"), f"{source}: version", lo=1, null=True, default=1)
    if version > VERSION:
        raise InputError(f"{source}: result version {version} is newer than this uwbc reads "
                         f"({VERSION}); update uwbc")
    devs = doc.get("devices")
    if not isinstance(devs, list) or not devs:
        raise InputError(f"{source}: key 'devices' is missing or empty")
    if len(devs) > MAX_DEVICES:
        raise InputError(f"{source}: {len(devs)} devices, at most {MAX_DEVICES}")
    pairs = [_device(d, k, source) for k, d in enumerate(devs)]
    ids = [p[0] for p in pairs]
    if len(set(ids)) != len(ids):
        raise InputError(f"{source}: a device id appears twice in 'devices'")
    anchors = [i for i, r in pairs if r == "anchor"]
    ck.number(doc.get("sigma_uwb_m"), f"{source}: sigma_uwb_m", lo=0.0, hi=MAX_SIGMA_UWB_M)
    if not doc["sigma_uwb_m"] > 0:
        raise InputError(f"{source}: sigma_uwb_m: must be positive, got {ck.shown(doc['sigma_uwb_m'])}")
    a_ids = ck.array(doc.get("anchor_ids"), f"{source}: anchor_ids", null=True)
    for k, a in enumerate(a_ids):
        check_id(a, f"{source}: anchor_ids[{k}]")
    if a_ids and (sorted(a_ids) != sorted(anchors)):
        raise InputError(f"{source}: 'anchor_ids' does not match the anchors in 'devices'")
    cov = doc.get("anchor_covariance")
    if isinstance(cov, dict):
        where = f"{source}: anchor_covariance"
        ck.covariance_array(unpack_matrix(cov, 3 * len(a_ids or anchors), where), where,
                            max_var=MAX_VARIANCE_M2)
    elif cov is not None:
        ck.covariance(cov, 3 * len(a_ids or anchors), f"{source}: anchor_covariance",
                      max_var=MAX_VARIANCE_M2)
    _outliers(doc, source)
    for k, w in enumerate(ck.array(doc.get("warnings"), f"{source}: warnings", null=True)):
        ck.text(w, f"{source}: warnings[{k}]")
    for k, u in enumerate(ck.array(doc.get("unlocated"), f"{source}: unlocated", null=True)):
        check_id(u, f"{source}: unlocated[{k}]")
    for key in ("relative", "success", "sigma_uwb_estimated"):
        ck.boolean(doc.get(key), f"{source}: {key}", null=True)
    for key in ("frame", "message"):
        ck.text(doc.get(key), f"{source}: {key}", null=True)
    ck.number(doc.get("chi2"), f"{source}: chi2", lo=0.0, null=True)
    for key in ("dof", "iterations", "rounds"):
        ck.integer(doc.get(key), f"{source}: {key}", lo=0, hi=2**31, null=True)
    for key in ("range_offset_m", "range_offset_std_m", "max_range_m"):
        ck.number(doc.get(key), f"{source}: {key}", lo=-_D, hi=_D, null=True)
    ck.number(doc.get("mirror_delta_chi2"), f"{source}: mirror_delta_chi2", null=True)
    ck.mapping(doc.get("options"), f"{source}: options", null=True)
