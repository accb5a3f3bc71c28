"""The revisit (``uwbc check``): months later, have anchors moved? (app.core.site.revisit)

The simulated site starts, every USB device is identified, the anchors range to each other
for a while (the tag is not needed), and their ranges, corrected with the calibrations the
database holds (hardware delays, the shipped bias shape), are tested against the stored
result's positions. Moved anchors are named with the size of the move and located again
holding the unmoved ones; the updated result, in the same world frame, gets ``"moved"``.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from app.core.site import revisit as rv
from app.core.site.layout import load_site
from app.core.topology.result_json import read_result, result_to_dict, write_json
from app.errors import InputError
from app.workflow import devicecal as dc
from app.workflow import ranges as rg
from app.workflow.collect import Collector
from app.workflow.simsite import SimulatedSite
from app.workflow.station import Station, identify, statuses

log = logging.getLogger(__name__)

#: Device seconds the anchors range before the test, and ranges a link needs.
RANGE_SECONDS = 6.0
MIN_LINK_RANGES = 20


@dataclass
class RevisitReport:
    """What the revisit found: per-anchor tests, the moved ids, the files."""

    out_dir: Path
    tests: list = field(default_factory=list)
    moved: list = field(default_factory=list)
    files: dict = field(default_factory=dict)
    warnings: list = field(default_factory=list)
    session_id: int | None = None


def check_inputs(site_path, result_path, out_dir):
    """The site, the stored result and the output folder, or one InputError."""
    site = load_site(site_path)
    res = read_result(result_path)
    if res.relative:
        raise InputError(f"{result_path}: a relative result has no world frame to check against; "
                         "give the commissioning's surveyed result.json")
    anchors = [d.id for d in site.devices if d.role == "anchor"]
    missing = [a for a in res.anchor_ids if a not in anchors]
    if missing:
        raise InputError(f"{result_path}: anchors {', '.join(missing)} are not in the site "
                         f"{site.source}")
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"{out}: cannot create the output folder ({exc.strerror})") from None
    if (out / "result.json").resolve() == Path(result_path).resolve():
        raise InputError(f"{out}: the output folder holds the stored result; choose another")
    return site, res, out


def _links(ex, cals, shape, ids, skip) -> list[rv.Link]:
    data = rg.topology_ranges(ex, cals, shape, ids, [])
    data, _ = rg.drop_moving_rows(data)
    counts: dict[tuple[str, str], int] = {}
    dev = data.device_ids
    for i, j in zip(data.from_index, data.to_index):
        key = tuple(sorted((dev[i], dev[j])))
        counts[key] = counts.get(key, 0) + 1
    pairs, _ = rg.pair_means(data, cals)
    out = []
    pid = pairs.device_ids
    for i, j, r, s in zip(pairs.from_index, pairs.to_index, pairs.range_m, pairs.std_m):
        a, b = pid[i], pid[j]
        key = tuple(sorted((a, b)))
        if a in ids and b in ids and key not in skip and counts.get(key, 0) >= MIN_LINK_RANGES:
            out.append(rv.Link(ids.index(a), ids.index(b), float(r), float(s), counts[key]))
    return out


def check(site_path, result_path, out_dir, store, *, speed: float = 2.0,
          seconds: float = RANGE_SECONDS, progress: Callable[[float, str], None] | None = None,
          should_stop: Callable[[], bool] | None = None, timeout_s: float = 60.0) -> RevisitReport:
    """Range again, test every anchor, locate the moved ones; DIR/result.json updated."""
    say = progress or (lambda f, t: None)
    stop = should_stop or (lambda: False)
    site, res, out = check_inputs(site_path, result_path, out_dir)
    report = RevisitReport(out_dir=out)
    ids = list(res.anchor_ids)
    sim = SimulatedSite(site, speed=speed)
    station = None
    try:
        say(0.0, f"starting the simulated site {site.name}")
        ports = sim.start()
        idents = identify(list(ports.values()))
        devices = statuses(idents, store)
        cfg = devices[0].uwb_config
        known = {}
        for d in devices:
            if d.ranges and d.known_delay:
                cal = store.current_calibration(d.eui64, cfg).hw_delay
                known[d.id] = (cal.delay_ns, cal.std_ns if cal.std_ns is not None else math.nan)
        unknown = sorted(a for a in ids if a not in known)
        if unknown:
            raise InputError(f"{', '.join(unknown)}: no hardware delay in the calibration database "
                             f"for {cfg}; the ranges cannot be compared (give the --db of the "
                             "commissioning)")
        cals = dc.calibrations(devices, None, known, {}, "")
        shape = store.default_bias(cfg)
        sid = store.begin_session(kind="revisit", site=site.name, meta={"simulated": True})
        report.session_id = sid
        writer = store.journal(sid)
        col = Collector([d.id for d in devices], [d.id for d in devices if d.role == "tag"])
        station = Station({d.id: d.port for d in devices if d.ranges}, writer, col)
        station.start()
        say(0.1, f"the anchors range to each other for {seconds:g} s")
        t0 = time.monotonic()

        def enough() -> bool:
            if time.monotonic() - t0 < seconds / speed:
                return False
            links = rg.anchor_links(col.snapshot(), ids, MIN_LINK_RANGES)
            return all(len(links.get(a, ())) >= 3 for a in ids)

        station.run_until(enough, seconds / speed + timeout_s, stop)
        ex = col.snapshot()
    finally:
        if station is not None:
            station.close()
            writer.close()
            store.end_session(report.session_id, received=station.recorder.exchanges,
                              lost=station.lost, meta={})
        sim.close()
    skip = {tuple(sorted((o.from_id, o.to_id))) for o in res.outliers if o.coord is None}
    links = _links(ex, cals, shape, ids, skip)
    pos = np.array([res.position(a) for a in ids])
    cov = res.anchor_cov_m2
    first = rv.moved_anchors(ids, pos, cov, links, alpha=0.0)[1]  # all links, nobody flagged
    moved, after = rv.moved_anchors(ids, pos, cov, links)  # unmoved: without the moved' links
    held = [k for k in range(len(ids)) if k not in moved]
    new_pos, new_cov = pos.copy(), cov.copy()
    for k in moved:
        p, c = rv.relocate(k, pos, cov, links, held)
        new_pos[k] = p
        b = slice(3 * k, 3 * k + 3)
        new_cov[b, :] = 0.0
        new_cov[:, b] = 0.0
        new_cov[b, b] = c
    for k, a in enumerate(ids):
        n, c2, p, other, e = (first if k in moved else after).get(
            k, (0, math.nan, math.nan, k, math.nan))
        m = k in moved
        report.tests.append(rv.AnchorTest(
            a, n, c2, p, m, float(np.linalg.norm(new_pos[k] - pos[k])) if m else math.nan,
            tuple(float(v) for v in new_pos[k]), tuple(map(tuple, new_cov[3 * k:3 * k + 3, 3 * k:3 * k + 3])),
            ids[other], e))
    report.moved = [ids[k] for k in moved]
    updated = _updated(res, ids, new_pos, new_cov)
    doc = result_to_dict(updated)
    doc["moved"] = report.moved
    doc["revisit"] = {"links": len(links), "alpha": rv.ALPHA, "anchors": [
        {"id": t.id, "links": t.links, "chi2": _num(t.chi2), "p_value": _num(t.p_value),
         "moved": t.moved, "move_m": _num(t.move_m) if t.moved else None,
         "worst_link": t.worst_link, "worst_residual_m": _num(t.worst_residual_m)}
        for t in report.tests]}
    report.files["result"] = out / "result.json"
    write_json(report.files["result"], doc)
    return report


def _num(v) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


def _updated(res, ids, pos, cov):
    """The stored result with the anchors' new positions and covariances (same frame)."""
    positions = res.positions_m.copy()
    marg = res.marginals_m2.copy()
    for k, a in enumerate(ids):
        i = res.ids.index(a)
        positions[i] = pos[k]
        marg[i] = cov[3 * k:3 * k + 3, 3 * k:3 * k + 3]
    return replace(res, positions_m=positions, marginals_m2=marg, anchor_cov_m2=cov)
