"""Ranges for topology discovery from the collected exchanges, corrected per device.

A range between devices a and b is the DS-TWR range of the exchange (paper eq. 2) minus the
RSSI bias shape a1 tanh(a2 (rssi + a3)) (eq. 8) and minus c (X_a + X_b) / 2 (eq. 11, the
hardware delays, which also carry eq. 8's global shift a4). Exchanges with the tag while it
stood at a stop become ranges to that stop, a device of its own for the solver.
"""

from __future__ import annotations

import fnmatch
from typing import Iterable, Mapping

import numpy as np

from app.core.ranging.bias import shape_m
from app.core.ranging.constants import SPEED_OF_LIGHT_AIR_M_S
from app.core.site.flow import MIN_RANGES_PER_LINK, DeviceCal, StopStatus
from app.core.topology.data import RangeData
from app.workflow.collect import Exchanges

#: Tag stops are named TAG@K (K from 1); this pattern tells the solver which ids are stops.
STOP_GLOB = "*@*"


def stop_id(tag: str, index: int) -> str:
    """Name of the tag's stop ``index`` (0-based) in ranges files and results."""
    return f"{tag}@{index + 1}"


def is_stop(device_id: str) -> bool:
    return fnmatch.fnmatchcase(device_id, STOP_GLOB)


def physical_id(device_id: str) -> str:
    """The device behind an id: the tag of a stop (T1@3 -> T1), else the id itself."""
    return device_id.split("@", 1)[0] if is_stop(device_id) else device_id


def _delays(ids: tuple[str, ...], cals: Mapping[str, DeviceCal]) -> np.ndarray:
    return np.array([cals[d].delay_ns if d in cals else 0.0 for d in ids], dtype=float)


def corrected_ranges(ex: Exchanges, cals: Mapping[str, DeviceCal], shape) -> np.ndarray:
    """(n,) ranges [m] with the bias shape and the hardware delays removed."""
    x = _delays(ex.ids, cals)
    bias = shape_m(ex.rssi_dbm, shape) if shape is not None else np.zeros(len(ex))
    bias = np.where(np.isfinite(bias), bias, 0.0)
    # eq. 11: c (X_a + X_b) / 2, X in ns
    hw = SPEED_OF_LIGHT_AIR_M_S * 0.5 * (x[ex.a] + x[ex.b]) * 1e-9 if len(ex) else np.zeros(0)
    return ex.range_m - bias - hw


def selection(ex: Exchanges, anchors: Iterable[str], tags: Iterable[str]) -> tuple[np.ndarray, list, list]:
    """Rows usable for topology: anchor-anchor always, anchor-tag while the tag was at a stop.

    Returns (rows (k,) int, from ids, to ids) with the tag replaced by its stop's name.
    """
    anchors, tags = set(anchors), set(tags)
    is_anchor = np.array([d in anchors for d in ex.ids], dtype=bool)
    is_tag = np.array([d in tags for d in ex.ids], dtype=bool)
    if not len(ex):
        return np.zeros(0, dtype=np.int64), [], []
    aa = is_anchor[ex.a] & is_anchor[ex.b]
    at = ((is_anchor[ex.a] & is_tag[ex.b]) | (is_tag[ex.a] & is_anchor[ex.b])) & (ex.stop >= 0)
    rows = np.flatnonzero(aa | at)
    names = []
    stop_names = [s for s in ex.stops]
    for k in rows:
        a, b = ex.ids[ex.a[k]], ex.ids[ex.b[k]]
        if ex.stop[k] >= 0:
            s = stop_names[ex.stop[k]]
            a = s if a in tags else a
            b = s if b in tags else b
        names.append((a, b))
    return rows, [n[0] for n in names], [n[1] for n in names]


def topology_ranges(ex: Exchanges, cals: Mapping[str, DeviceCal], shape, anchors: Iterable[str],
                    tags: Iterable[str], source: str = "recorded ranges") -> RangeData:
    """The solver's input (app.core.topology.data.RangeData), tag stops named TAG@K."""
    rows, f, t = selection(ex, anchors, tags)
    r = corrected_ranges(ex, cals, shape)[rows]
    ok = np.isfinite(r) & (r > 0)
    keep = np.flatnonzero(ok)
    return RangeData.from_rows([f[k] for k in keep], [t[k] for k in keep], r[keep],
                               rssi_dbm=ex.rssi_dbm[rows][keep], tags=STOP_GLOB, source=source)


def stop_statuses(ex: Exchanges, anchors: Iterable[str], tags: Iterable[str]) -> dict[str, StopStatus]:
    """Ranges per anchor at every tag stop recorded so far."""
    anchors = list(anchors)
    aset, tset = set(anchors), set(tags)
    is_anchor = np.array([d in aset for d in ex.ids], dtype=bool)
    is_tag = np.array([d in tset for d in ex.ids], dtype=bool)
    out = {}
    if len(ex) and ex.ids:
        at = ((is_anchor[ex.a] & is_tag[ex.b]) | (is_tag[ex.a] & is_anchor[ex.b])) & (ex.stop >= 0)
        anchor_end = np.where(is_anchor[ex.a], ex.a, ex.b)
    for k, s in enumerate(ex.stops):
        counts = np.bincount(anchor_end[at & (ex.stop == k)], minlength=len(ex.ids))
        per = tuple((a, int(counts[ex.ids.index(a)])) for a in anchors
                    if a in ex.ids and counts[ex.ids.index(a)])
        out[s] = StopStatus(s, k, per)
    return out


def anchor_links(ex: Exchanges, anchors: Iterable[str],
                 min_ranges: int = MIN_RANGES_PER_LINK) -> dict[str, tuple[str, ...]]:
    """For each anchor, the other anchors it has at least ``min_ranges`` ranges with."""
    anchors = list(anchors)
    idx = {d: k for k, d in enumerate(ex.ids)}
    out = {}
    for a in anchors:
        partners = []
        for b in anchors:
            if b == a or a not in idx or b not in idx:
                continue
            n = int(np.count_nonzero(ex.between(a, b)))
            if n >= min_ranges:
                partners.append(b)
        out[a] = tuple(partners)
    return out


def write_ranges_csv(path, data: RangeData) -> None:
    """The ranges as ``uwbc solve`` reads them: from,to,range_m,rssi_dbm."""
    from app.core.files.tables import format_float, write_csv

    ids = data.device_ids
    rows = ((ids[i], ids[j], format_float(r, 4), format_float(q, 2))
            for i, j, r, q in zip(data.from_index, data.to_index, data.range_m, data.rssi_dbm))
    write_csv(path, ["from", "to", "range_m", "rssi_dbm"], rows)


#: Per-link error that averaging cannot remove [m]: the bias shape, antenna orientation.
LINK_FLOOR_M = 0.003
#: Share of the hardware-delay variance counted per link. A device's delay error is shared
#: by all its links and the solve absorbs part of it into that device's position (mostly
#: its height): counted in full, the demo site's pair residuals came out at chi2 / dof 0.24
#: (the covariance too pessimistic); left out, well-measured anchor-to-anchor links failed
#: the outlier test. Half is consistent with both (chi2 / dof about 0.4, no false outlier).
DELAY_SHARE = 0.5


def link_sigma_m(a: str, b: str, cals: Mapping[str, DeviceCal], floor_m: float = LINK_FLOOR_M,
                 share: float = DELAY_SHARE) -> float:
    """Error of the mean of many ranges between a and b that averaging does not remove [m]:
    the floor and ``share`` of (c / 2)^2 (std_Xa^2 + std_Xb^2) from the delays (eq. 11)."""
    var = floor_m ** 2
    for d in (a, b):
        c = cals.get(d)
        if c is not None and np.isfinite(c.std_ns):
            var += share * (SPEED_OF_LIGHT_AIR_M_S * 0.5 * c.std_ns * 1e-9) ** 2
    return float(np.sqrt(var))


#: A single range further than this from its pair's median (and more than ROW_REJECT_MAD
#: robust sigmas) was recorded while something moved (the tag on its way to a stop).
ROW_REJECT_M = 0.3
ROW_REJECT_MAD = 6.0


def drop_moving_rows(data: RangeData) -> tuple[RangeData, int]:
    """Leave out single ranges far from their pair's median; returns the rest and the count."""
    n = data.n_devices
    key = np.minimum(data.from_index, data.to_index) * n + np.maximum(data.from_index, data.to_index)
    keys, inv = np.unique(key, return_inverse=True)
    med = np.zeros(keys.size)
    mad = np.zeros(keys.size)
    order = np.argsort(inv, kind="stable")
    bounds = np.searchsorted(inv[order], np.arange(keys.size + 1))
    for k in range(keys.size):
        r = data.range_m[order[bounds[k]:bounds[k + 1]]]
        med[k] = np.median(r)
        mad[k] = 1.4826 * np.median(np.abs(r - med[k]))
    dev = np.abs(data.range_m - med[inv])
    bad = (dev > ROW_REJECT_M) & (dev > ROW_REJECT_MAD * mad[inv])
    if not bad.any():
        return data, 0
    keep = ~bad
    ids = data.device_ids
    out = RangeData.from_rows([ids[i] for i in data.from_index[keep]],
                              [ids[j] for j in data.to_index[keep]], data.range_m[keep],
                              std_m=data.std_m[keep], rssi_dbm=data.rssi_dbm[keep],
                              tags=STOP_GLOB, source=data.source)
    return out, int(bad.sum())


def pair_means(data: RangeData, cals: Mapping[str, DeviceCal] | None = None,
               min_rows_for_scatter: int = 10) -> tuple[RangeData, float]:
    """One range per pair: the mean of its rows with std_m = sqrt(s^2 / n + b^2).

    s is the pair's own scatter (the pooled one when it has fewer than
    ``min_rows_for_scatter`` rows), b the link's systematic error (:func:`link_sigma_m`; a
    stop counts as its tag). Also returns the pooled scatter of one range about its pair
    mean [m]: the sigma_UWB of a single new range (eq. 13), which eq. 18 needs.
    """
    n = data.n_devices
    lo = np.minimum(data.from_index, data.to_index)
    hi = np.maximum(data.from_index, data.to_index)
    keys, inv = np.unique(lo * n + hi, return_inverse=True)
    count = np.bincount(inv)
    mean = np.bincount(inv, weights=data.range_m) / count
    dev2 = np.bincount(inv, weights=(data.range_m - mean[inv]) ** 2)
    dof = np.maximum(count - 1, 0)
    pooled = float(np.sqrt(dev2.sum() / max(dof.sum(), 1)))
    own = np.where(count >= min_rows_for_scatter, np.sqrt(dev2 / np.maximum(dof, 1)), pooled)
    q = np.bincount(inv, weights=np.nan_to_num(data.rssi_dbm, nan=0.0))
    qn = np.bincount(inv, weights=np.isfinite(data.rssi_dbm).astype(float))
    ids = data.device_ids
    f = [ids[k // n] for k in keys]
    t = [ids[k % n] for k in keys]
    b = np.array([link_sigma_m(physical_id(x), physical_id(y), cals or {}) for x, y in zip(f, t)])
    std = np.sqrt(own ** 2 / count + b ** 2)
    out = RangeData.from_rows(f, t, mean, std_m=std,
                              rssi_dbm=np.where(qn > 0, q / np.maximum(qn, 1), np.nan),
                              tags=STOP_GLOB, source=data.source)
    return out, pooled


def write_pair_ranges_csv(path, data: RangeData, counts=None) -> None:
    """Pair ranges as ``uwbc solve`` reads them: from,to,range_m,std_m,rssi_dbm."""
    from app.core.files.tables import format_float, write_csv

    ids = data.device_ids
    rows = ((ids[i], ids[j], format_float(r, 4), format_float(s, 5), format_float(q, 2))
            for i, j, r, s, q in zip(data.from_index, data.to_index, data.range_m, data.std_m,
                                     data.rssi_dbm))
    write_csv(path, ["from", "to", "range_m", "std_m", "rssi_dbm"], rows)


def solve_input(ex: Exchanges, cals: Mapping[str, DeviceCal], shape, anchors: Iterable[str],
                tags: Iterable[str]) -> tuple[RangeData, float, int, int]:
    """What the solver gets: one range per pair (:func:`pair_means`), the sigma of one range,
    the number of single ranges behind them and of those left out (:func:`drop_moving_rows`)."""
    rows = topology_ranges(ex, cals, shape, anchors, tags)
    rows, dropped = drop_moving_rows(rows)
    pairs, sigma = pair_means(rows, cals)
    return pairs, sigma, rows.n_rows, dropped
