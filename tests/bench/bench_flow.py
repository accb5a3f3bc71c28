"""Commissioning benchmarks: the live path has to keep up with the devices.

1. Collector.add: recorder rows into numpy buffers with their DS-TWR range (eq. 2), in
   batches as the link workers deliver them, against a plain Python loop over the same rows
   into lists (target: >= 20 000 exchanges/s, ten times what a 20-anchor AURA network
   reports). Reading the rows is per-row Python either way, so the two are about as fast;
   the buffers pay off in 2.
2. Collector.snapshot of 200 000 exchanges, which the pages read five times a second,
   against making arrays from the baseline's lists (target: <= 25 ms).
3. One live re-solve of the demo hall (60 000 exchanges): ranges, pair means, the solve
   with the survey and the eq. 18 map (target: <= 2 s, so the map follows the data), with
   the same ranges solved row by row for reference (the solver groups rows by pair itself,
   so the times are close; the pair means are there for their uncertainties, not speed).
"""

from __future__ import annotations

import time

import numpy as np

from app.core.ranging.constants import SPEED_OF_LIGHT_AIR_M_S, TICK_S, WRAP_40
from app.core.ranging.defaults import default_bias
from app.core.site.layout import load_site
from app.resources import DEMO_SITE, DEMO_SURVEY
from app.workflow import ranges as rg
from app.workflow import solver
from app.workflow.collect import Collector, Exchanges
from app.workflow.survey import check_file

ROWS = 200_000
BATCH = 500
ADD_TARGET = 20_000.0
SNAPSHOT_TARGET_S = 0.025
SOLVE_TARGET_S = 2.0


def _rows(n: int, rng) -> list[dict]:
    ids = ["A1", "A2", "A3", "A4", "A5", "A6", "A7", "A8", "T1"]
    out = []
    tof = rng.uniform(300, 5000, n).astype(np.int64)
    start = rng.integers(0, WRAP_40, n)
    for k in range(n):
        a, b = rng.choice(9, 2, replace=False)
        p = int(start[k])
        t = int(tof[k])
        st = (p, p + t + 77, p + t + 40_077, p + 2 * t + 40_000, p + 2 * t + 75_000, p + 3 * t + 75_077)
        row = {"initiator": ids[a], "responder": ids[b], "time_s": k * 1e-3, "side": "responder",
               "rssi_dbm": -80.0, "range_m": 0.0}
        row.update(zip(("poll_tx", "poll_rx", "resp_tx", "resp_rx", "final_tx", "final_rx"),
                       (v % WRAP_40 for v in st)))
        out.append(row)
    return out


def _python_add(rows: list[dict]):
    """Baseline: eq. 2 one exchange at a time into Python lists (no arrays for the views)."""
    mask = WRAP_40 - 1
    c = SPEED_OF_LIGHT_AIR_M_S * TICK_S
    cols = {"a": [], "b": [], "t": [], "r": [], "q": []}
    ids: dict[str, int] = {}
    for r in rows:
        if r.get("side") != "responder":
            continue
        ra = float((r["resp_rx"] - r["poll_tx"]) & mask)
        db = float((r["resp_tx"] - r["poll_rx"]) & mask)
        da = float((r["final_tx"] - r["resp_rx"]) & mask)
        rb = float((r["final_rx"] - r["resp_tx"]) & mask)
        cols["r"].append((ra * rb - da * db) / (ra + rb + da + db) * c)
        cols["a"].append(ids.setdefault(r["initiator"], len(ids)))
        cols["b"].append(ids.setdefault(r["responder"], len(ids)))
        cols["t"].append(r["time_s"])
        cols["q"].append(r["rssi_dbm"])
    return cols


def _lists_to_arrays(cols) -> dict:
    """What the baseline needs before every redraw: arrays from its lists."""
    return {k: np.array(v) for k, v in cols.items()}


def bench_add() -> bool:
    rows = _rows(ROWS, np.random.default_rng(2))
    best_fast = best_slow = np.inf
    for _ in range(3):
        c = Collector(["A1", "A2", "A3", "A4", "A5", "A6", "A7", "A8", "T1"], ["T1"])
        t0 = time.perf_counter()
        for k in range(0, ROWS, BATCH):
            c.add(rows[k:k + BATCH])
        best_fast = min(best_fast, time.perf_counter() - t0)
        t0 = time.perf_counter()
        base = _python_add(rows)
        best_slow = min(best_slow, time.perf_counter() - t0)
    ex = c.snapshot()
    assert np.allclose(ex.range_m, _lists_to_arrays(base)["r"], atol=1e-9)
    rate = ROWS / best_fast
    print(f"{'collector add (batches of 500)':<40} {best_fast:8.3f} s  {rate:10.0f} exchanges/s")
    print(f"{'plain Python, same rows':<40} {best_slow:8.3f} s  {ROWS / best_slow:10.0f} exchanges/s"
          f"   ratio {best_slow / best_fast:5.2f}x")
    print("  (not the same work: the collector also skips rows with a missing stamp, keeps the "
          "initiators' eq. 7 rows,\n   computes each responder's clock ratio (ppm), assigns tag "
          "stops and takes a lock; both read\n   the rows in Python, so a ratio near 1 is expected "
          "and the target is the rate)")
    t_snap = np.inf
    for _ in range(5):
        c.add(rows[:BATCH])  # something new, so the snapshot is rebuilt
        t0 = time.perf_counter()
        c.snapshot()
        t_snap = min(t_snap, time.perf_counter() - t0)
    t_lists = np.inf
    for _ in range(5):
        t0 = time.perf_counter()
        _lists_to_arrays(base)
        t_lists = min(t_lists, time.perf_counter() - t0)
    print(f"{'snapshot of ' + str(len(c)) + ' exchanges':<40} {t_snap * 1000:8.2f} ms  "
          f"(target <= {SNAPSHOT_TARGET_S * 1000:.0f} ms)")
    print(f"{'arrays from the Python lists':<40} {t_lists * 1000:8.2f} ms"
          f"{'':17}ratio {t_lists / t_snap:5.2f}x")
    ok = rate >= ADD_TARGET and t_snap <= SNAPSHOT_TARGET_S
    print(f"target >= {ADD_TARGET:.0f} exchanges/s: {'met' if rate >= ADD_TARGET else 'MISSED'}")
    return ok


def _hall_exchanges(n: int, rng) -> tuple[Exchanges, list[str], list[str]]:
    site = load_site(DEMO_SITE)
    anchors = [d.id for d in site.devices if d.role == "anchor"]
    pos = {d.id: np.array(d.position_m) for d in site.devices if d.role == "anchor"}
    stops = [f"T1@{k + 1}" for k in range(len(site.tag_path))]
    ids = anchors + ["T1"]
    a, b, r, s = [], [], [], []
    for _ in range(n):
        if rng.random() < 0.6:
            i, j = rng.choice(len(anchors), 2, replace=False)
            d = np.linalg.norm(pos[anchors[i]] - pos[anchors[j]])
            a.append(i), b.append(j), s.append(-1)
        else:
            i, k = int(rng.integers(len(anchors))), int(rng.integers(len(stops)))
            d = np.linalg.norm(pos[anchors[i]] - np.array(site.tag_path[k]))
            a.append(i), b.append(len(anchors)), s.append(k)
        r.append(d + rng.normal(0, 0.03) + (0.8 if {a[-1], b[-1]} == {0, 2} and s[-1] < 0 else 0))
    m = len(a)
    ex = Exchanges(ids=tuple(ids), stops=tuple(stops), a=np.array(a), b=np.array(b),
                   time_s=np.arange(m, dtype=float), range_m=np.array(r), rssi_dbm=np.full(m, np.nan),
                   ppm=np.zeros(m), stop=np.array(s), ds=np.ones(m, dtype=bool))
    return ex, anchors, ["T1"]


def bench_resolve() -> bool:
    ex, anchors, tags = _hall_exchanges(60_000, np.random.default_rng(4))
    survey = check_file(DEMO_SURVEY, anchors).survey
    shape = default_bias(5, 64)
    t0 = time.perf_counter()
    data, sigma, _, _ = rg.solve_input(ex, {}, shape, anchors, tags)
    res = solver.solve(data, survey, sigma_uwb_m=sigma)
    solver.heatmap(res)
    fast = time.perf_counter() - t0
    t0 = time.perf_counter()
    rows = rg.topology_ranges(ex, {}, shape, anchors, tags)
    res_rows = solver.solve(rows, survey)
    solver.heatmap(res_rows)
    slow = time.perf_counter() - t0
    print(f"{'live re-solve, pair means + map':<40} {fast:8.3f} s   ({data.n_rows} links)")
    print(f"{'the same ranges row by row + map':<40} {slow:8.3f} s   ({rows.n_rows} rows)"
          f"   ratio {slow / fast:5.2f}x")
    ok = fast <= SOLVE_TARGET_S and res.success
    print(f"target <= {SOLVE_TARGET_S:g} s: {'met' if ok else 'MISSED'}")
    return ok


def main() -> int:
    ok = bench_add()
    ok &= bench_resolve()
    return 0 if ok else 1
