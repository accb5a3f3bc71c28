"""System calibration benchmark: accuracy (Monte Carlo, real data) and speed (ratios against
naive formulations measured in the same run).

How each number is computed (see tests/bench/system_mc.py for the Monte Carlo details):
* Hall: field-findings.md, 20 x 15 x 3 m, 8 anchors at 2.5-3.2 m (4 corners surveyed with
  sigma_GA 1 cm, 4 free), 10 tag stops at 0.8-1.5 m, every anchor-anchor and anchor-tag pair
  ranged (all within the 30 m radio range), sigma 5 cm; a new geometry per trial (seeds 1000..).
* RMSE / CRLB = sqrt(sum over trials of the free anchors' squared position errors) /
  sqrt(sum over trials of the trace of the true-geometry CRLB block of the free anchors)
  (inverse Fisher information J'WJ at the truth, all ranged pairs, the same survey).
* coverage: share of free anchors whose true position satisfies d' C^-1 d <= 9 with C the
  solve's 3 x 3 marginal (97.07 % expected for 3 degrees of freedom).
* NLOS: 5 % of the pairs get +0.3..+1.5 m (all rows of a pair alike). recall = found NLOS
  pairs / NLOS pairs; false = rejected pairs that were not NLOS, per trial (mean and max);
  mirrored = trials whose estimate is closer to the mirror image of the truth across the
  surveyed anchors' plane.
* LIAS: the real hall of realdata (5 trolley poses x 3 tags, every 50th row), 4 corners
  surveyed; the other 4 anchors against the README (error, inside their 3-sigma ellipsoid).
* Speed: the median of repeated runs; the naive baselines are the textbook formulations
  (dense finite-difference Jacobians with scipy.optimize.least_squares and dense leverages;
  eq. 18 as written with a 3n x 3n inverse per point, batched; a per-point loop).
"""

from __future__ import annotations

import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import scipy.optimize

from app.core.uncertainty import heatmap

from tests.fixtures import scenarios
from app.core.topology.data import Survey, pair_table
from app.core.topology.pipeline import SolveOptions, solve_topology
from tests.bench import lias, system_mc
from tests.conftest import shared_dir

TRIALS = int(__import__("os").environ.get("UWBC_BENCH_TRIALS", "400"))
failures: list[str] = []


def check(name: str, ok: bool, text: str) -> None:
    print(f"  {'ok  ' if ok else 'MISS'} {name}: {text}")
    if not ok:
        failures.append(name)


def timed(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def monte_carlo() -> None:
    print(f"\nHall Monte Carlo, {TRIALS} trials per row")
    print(f"  {'case':34s}{'RMSE/CRLB':>10}{'cover %':>9}{'recall':>8}{'false/trial':>13}"
          f"{'mirrored':>9}")
    rows = {}
    for name, nlos, given in (("gaussian, sigma given", 0.0, True),
                              ("gaussian, sigma estimated", 0.0, False),
                              ("5 % NLOS, sigma given", 0.05, True),
                              ("5 % NLOS, sigma estimated", 0.05, False)):
        s = system_mc.run_hall(TRIALS, nlos, given)
        rows[name] = s
        rec = f"{s.recall:.3f}" if nlos else "-"
        print(f"  {name:34s}{s.rmse_over_crlb:10.3f}{100 * s.coverage:9.2f}{rec:>8}"
              f"{s.false_mean:8.2f} (max {s.false_max}){s.mirrored:6d}")
    g, n = rows["gaussian, sigma given"], rows["5 % NLOS, sigma given"]
    check("gaussian RMSE/CRLB <= 1.05", g.rmse_over_crlb <= 1.05, f"{g.rmse_over_crlb:.3f}")
    check("gaussian coverage within 1.5 of 97.07 %", abs(100 * g.coverage - 97.07) <= 1.5,
          f"{100 * g.coverage:.2f} %")
    check("NLOS RMSE/CRLB <= 1.15 (prototype 1.32)", n.rmse_over_crlb <= 1.15,
          f"{n.rmse_over_crlb:.3f}")
    check("NLOS coverage >= 95 %", n.coverage >= 0.95, f"{100 * n.coverage:.2f} %")
    check("NLOS recall >= 95 %", n.recall >= 0.95, f"{100 * n.recall:.1f} %")
    check("NLOS false rejections <= 1 per trial", n.false_mean <= 1.0,
          f"mean {n.false_mean:.2f}, max {n.false_max}")
    check("no mirrored solution", n.mirrored == 0 and g.mirrored == 0,
          f"{g.mirrored + n.mirrored} mirrored")


def real_data() -> None:
    print("\nLIAS hall (real data, anchor-to-tag ranges only, A0 A2 A4 A6 surveyed)")
    rd = lias.load(shared_dir() / "realdata", every=50)
    tags = [d for d in rd.device_ids if d.startswith("T")]

    def with_tags(sv: Survey) -> Survey:
        xyz = np.vstack([sv.xyz_m, np.tile([np.nan, np.nan, 0.97], (len(tags), 1))])
        return Survey.from_rows(list(sv.ids) + tags, xyz,
                                np.r_[sv.std_m, np.full(len(tags), 0.05)])

    cases = [("4 corners", lias.survey(), False),
             ("4 corners, common offset", lias.survey(), True),
             ("+ heights of the other 4", lias.survey(heights_too=True), False),
             ("+ heights, common offset", lias.survey(heights_too=True), True),
             ("+ heights + tag heights 0.97+-0.05, offset",
              with_tags(lias.survey(heights_too=True)), True),
             ("4 corners, --device-offsets", lias.survey(), "dev"),
             ("+ heights, --device-offsets", lias.survey(heights_too=True), "dev")]
    print(f"  {'survey / model':44s}{'xy err A1 A3 A5 A7 [m]':>26}{'z err [m]':>26}"
          f"{'in 3sig':>8}{'offset [m]':>16}")
    truth_xy = lias.tag_truth_xy()
    for name, sv, off in cases:
        dev = off == "dev"
        res = solve_topology(rd, sv, SolveOptions(range_offset=bool(off) and not dev,
                                                  device_offsets=dev))
        errs, inside = [], 0
        for a in (1, 3, 5, 7):
            e = res.position(f"A{a}") - lias.ANCHORS_M[a]
            errs.append(e)
            inside += int(e @ np.linalg.solve(res.marginal(f"A{a}"), e) <= 9)
        errs = np.array(errs)
        xy = " ".join(f"{v:.3f}" for v in np.linalg.norm(errs[:, :2], axis=1))
        z = " ".join(f"{v:+.2f}" for v in errs[:, 2])
        o = f"{res.range_offset_m:+.3f}+-{res.range_offset_std_m:.3f}" if off else "-"
        if dev:  # the mean link offset (o_i + o_j over the links), the README's +0.18 m
            est = res.device_offsets
            o = f"{est.mean_link_offset_m:+.3f}+-{est.mean_link_offset_std_m:.3f}"
        print(f"  {name:44s}{xy:>26}{z:>26}{inside:>6}/4{o:>16}")
        if name == "4 corners":
            base = res
        tag_rms = np.sqrt(np.mean([np.sum((res.position(t)[:2] - truth_xy[t]) ** 2)
                                   for t in tags]))
        print(f"  {'':44s}tag stops xy RMS {tag_rms:.3f} m, sigma_UWB {res.sigma_uwb_m:.3f} "
              "m per row")
    worst = max(np.linalg.norm(base.position(f"A{a}")[:2] - lias.ANCHORS_M[a, :2])
                for a in (1, 3, 5, 7))
    check("LIAS free anchors within 0.3 m horizontally (4 corners)", worst < 0.3, f"{worst:.3f} m")
    print("  (--device-offsets: the mean link offset should be the README's +0.18 m; with the "
          "corners only the\n   offsets trade with the free anchors' heights, with heights "
          "surveyed the per-device deviations\n   take part of it: issue 9's target is open, "
          "see docs/system-calibration.md)")


def _naive_inputs(sc):
    """Observations and the start (the fast pipeline's result, slightly moved) for the naive
    pipeline, prepared outside the timing."""
    rd = sc.ranges
    ids = rd.device_ids
    p = pair_table(rd)
    sv = sc.survey
    sdev, scoord, sval, _ = sv.coordinates(ids)
    res0 = solve_topology(rd, sv, SolveOptions(sigma_uwb_m=0.05))
    x0 = np.array([res0.position(d) for d in ids]) + 0.05
    return p, sdev, scoord, sval, x0


def _naive_solve(inputs) -> np.ndarray:
    """Textbook pipeline: least_squares with a dense finite-difference Jacobian, soft-L1,
    then 3-sigma tests with dense leverages H = J (J'J)^-1 J', one rejection per refit."""
    p, sdev, scoord, sval, x0 = inputs
    active = np.ones(p.size, dtype=bool)

    def fun(th, act):
        x = th.reshape(-1, 3)
        d = np.linalg.norm(x[p.i[act]] - x[p.j[act]], axis=1)
        return np.r_[(p.median_m[act] - d) / 0.05, (x[sdev, scoord] - sval) / 0.01]

    th = scipy.optimize.least_squares(fun, x0.ravel(), loss="soft_l1", f_scale=2.0,
                                      args=(active,)).x
    for _ in range(20):
        out = scipy.optimize.least_squares(fun, th, args=(active,))
        th = out.x
        jac = out.jac
        h = np.einsum("ij,jk,ik->i", jac, np.linalg.pinv(jac.T @ jac), jac)
        w = out.fun / np.sqrt(np.clip(1 - h, 1e-9, None))
        wr = np.abs(w[: active.sum()])
        if wr.max() <= 3:
            break
        idx = np.flatnonzero(active)[np.argmax(wr)]
        active[idx] = False
    return th


def speed() -> None:
    print("\nSpeed (median of repeats; ratio = baseline / ours, same run)")
    sc = scenarios.hall(7, nlos_fraction=0.05)
    opts = SolveOptions(sigma_uwb_m=0.05)
    t_ours = timed(lambda: solve_topology(sc.ranges, sc.survey, opts), 15)
    inputs = _naive_inputs(sc)
    t_naive = timed(lambda: _naive_solve(inputs), 3)
    print(f"  hall robust solve: {1e3 * t_ours:.1f} ms; dense finite-difference "
          f"least_squares pipeline {1e3 * t_naive:.0f} ms (x{t_naive / t_ours:.1f})")
    check("hall robust solve <= 50 ms (prototype 87 ms)", t_ours <= 0.050, f"{1e3 * t_ours:.1f} ms")

    res = solve_topology(sc.ranges, sc.survey, opts)
    a = np.array([res.position(d) for d in res.anchor_ids])
    cov = res.anchor_cov_m2
    bounds = (0.0, 19.9, 0.0, 14.9)
    t_map = timed(lambda: heatmap.grid(a, cov, 0.05, 1.1, bounds, 0.1), 9)
    g = heatmap.grid(a, cov, 0.05, 1.1, bounds, 0.1)
    pts = np.column_stack([np.repeat(g.x_m[None], g.y_m.size, 0).ravel(),
                           np.repeat(g.y_m[:, None], g.x_m.size, 1).ravel(),
                           np.full(g.sigma3_m.size, 1.1)])
    t_batched = timed(lambda: _eq18_as_written(a, cov, 0.05, pts), 2)
    sub = pts[:: max(1, pts.shape[0] // 1500)]
    t_loop = timed(lambda: [heatmap.sigma3_naive(a, cov, 0.05, q) for q in sub], 1) \
        * pts.shape[0] / sub.shape[0]
    ref = _eq18_as_written(a, cov, 0.05, pts)
    diff = np.nanmax(np.abs(ref - g.sigma3_m.ravel()))
    print(f"  heatmap {g.x_m.size} x {g.y_m.size}: {1e3 * t_map:.1f} ms; eq. 18 as written, "
          f"batched {1e3 * t_batched:.0f} ms (x{t_batched / t_map:.1f}); per-point loop "
          f"{t_loop:.2f} s (x{t_loop / t_map:.0f}, timed on {sub.shape[0]} points); "
          f"max difference {diff:.1e} m")
    check("heatmap 200 x 150 <= 20 ms (prototype 140 ms)", t_map <= 0.020, f"{1e3 * t_map:.1f} ms")

    wh = scenarios.warehouse(0, 400)
    t_wh = timed(lambda: solve_topology(wh.ranges, wh.survey, opts), 3)
    fd_args = _warehouse_fd_inputs(wh)
    t_fd = timed(lambda: _warehouse_fd_final(*fd_args), 1)
    t_final = timed(lambda: _warehouse_our_final(wh, fd_args), 1)
    res_wh = solve_topology(wh.ranges, wh.survey, opts)
    tr = system_mc.evaluate(wh, res_wh)
    print(f"  warehouse 200 anchors x 400 stops ({wh.ranges.n_rows} ranges): whole robust "
          f"pipeline {t_wh:.2f} s; one final least-squares solve from the same start: ours "
          f"(analytic Jacobian, tags eliminated) {t_final:.2f} s, finite differences with "
          f"jac_sparsity (scipy trf + lsmr) {t_fd:.2f} s (x{t_fd / t_final:.1f}); outliers "
          f"found {tr.found}/{tr.n_nlos}, false "
          f"{tr.false_rej}, free anchors inside 3 sigma {tr.inside}/{tr.n_free}")
    check("warehouse 400 stops robust pipeline <= 2 s (prototype 5 s)", t_wh <= 2.0,
          f"{t_wh:.2f} s")
    big = scenarios.warehouse(1, 2000)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    res_big = solve_topology(big.ranges, big.survey, opts)
    t_big = time.perf_counter() - t0
    rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    n = len(res_big.ids)
    dense_mb = (3 * n) ** 2 * 8 / 1e6
    print(f"  warehouse 2000 stops ({big.ranges.n_rows} ranges, {3 * n} unknowns): "
          f"{t_big:.1f} s, peak memory grew by {(rss1 - rss0) / 1024:.0f} MB (a dense "
          f"Hessian alone would be {dense_mb:.0f} MB)")
    check("2000 stops without dense matrices", (rss1 - rss0) / 1024 < dense_mb / 2,
          f"+{(rss1 - rss0) / 1024:.0f} MB")


def _eq18_as_written(a, cov, sigma, pts, chunk=2000):
    """Eq. 18 literally, batched over points: (Ca^-1 + s^-2 Ja'Ja)^-1 per point."""
    n = a.shape[0]
    c_inv = np.linalg.inv(cov)
    out = np.empty(pts.shape[0])
    for s in range(0, pts.shape[0], chunk):
        p = pts[s:s + chunk]
        diff = p[:, None, :] - a[None]
        u = diff / np.linalg.norm(diff, axis=2)[:, :, None]
        ja = np.zeros((p.shape[0], n, 3 * n))
        for i in range(n):
            ja[:, i, 3 * i:3 * i + 3] = -u[:, i]
        inner = np.linalg.inv(c_inv + np.einsum("pki,pkj->pij", ja, ja) / sigma**2)
        tja = np.einsum("pki,pkj->pij", u, ja) / sigma**2
        info = np.einsum("pki,pkj->pij", u, u) / sigma**2 - tja @ inner @ np.swapaxes(tja, 1, 2)
        c = np.linalg.inv(info)[:, :2, :2]
        out[s:s + chunk] = 3 * np.sqrt(np.linalg.eigvalsh(c)[:, -1])
    return out


def _warehouse_fd_inputs(wh):
    """Inliers, survey and a start 2 cm off the robust result, for the final-solve timing."""
    rd = wh.ranges
    p = pair_table(rd)
    res = solve_topology(rd, wh.survey, SolveOptions(sigma_uwb_m=0.05))
    ids = rd.device_ids
    x0 = np.array([res.position(d) for d in ids]) + 0.02
    out = {(o.from_id, o.to_id) for o in res.outliers}
    keep = np.array([(ids[a], ids[b]) not in out and (ids[b], ids[a]) not in out
                     for a, b in zip(p.i, p.j)])
    sv = wh.survey
    sdev = np.repeat([ids.index(d) for d in sv.ids], 3)
    scoord = np.tile(np.arange(3), len(sv.ids))
    return p, keep, sdev, scoord, sv.xyz_m.reshape(-1), x0


def _warehouse_fd_final(p, keep, sdev, scoord, sval, x0) -> None:
    """The final least-squares solve done the usual way: scipy least_squares (trf, lsmr)
    with a finite-difference Jacobian on the known sparsity."""
    import scipy.sparse as sp

    i, j, r = p.i[keep], p.j[keep], p.median_m[keep]
    m = i.size + sdev.size
    rows = np.r_[np.repeat(np.arange(i.size), 6), i.size + np.arange(sdev.size)]
    cols = np.r_[np.column_stack([3 * i, 3 * i + 1, 3 * i + 2, 3 * j, 3 * j + 1, 3 * j + 2]).ravel(),
                 3 * sdev + scoord]
    sparsity = sp.coo_matrix((np.ones(rows.size), (rows, cols)), shape=(m, x0.size))

    def fun(th):
        x = th.reshape(-1, 3)
        d = np.linalg.norm(x[i] - x[j], axis=1)
        return np.r_[(r - d) / 0.05, (x[sdev, scoord] - sval) / 0.01]

    scipy.optimize.least_squares(fun, x0.ravel(), jac_sparsity=sparsity, method="trf",
                                 tr_solver="lsmr", x_scale="jac")


def _warehouse_our_final(wh, fd_args) -> None:
    """The same final solve with app.core.topology.nls (analytic Jacobian, Schur elimination)."""
    from app.core.topology import nls

    p, keep, sdev, scoord, sval, x0 = fd_args
    rd = wh.ranges
    model = nls.Model(n=rd.n_devices, pair_p=p.i, pair_q=p.j, pair_r_m=p.median_m,
                      pair_sigma_m=np.full(p.size, 0.05), sv_dev=sdev, sv_coord=scoord,
                      sv_value_m=sval, sv_sigma_m=np.full(sdev.size, 0.01),
                      free=np.ones((rd.n_devices, 3), dtype=bool), eliminate=rd.is_tag.copy())
    nls.solve(model, x0, active=np.r_[keep, np.ones(sdev.size, dtype=bool)])


def main() -> int:
    if os.environ.get("OPENBLAS_NUM_THREADS") != "1":
        # Small dense factorisations (tens to hundreds of unknowns) run single-threaded: on a
        # shared 2-core machine OpenBLAS worker threads waiting for cores cost more than they
        # give. The benchmark therefore runs in a child process with one BLAS thread.
        env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
        print("(running with OPENBLAS_NUM_THREADS=1 in a child process)", flush=True)
        return subprocess.run([sys.executable, "-m", "tests.bench.bench_system"],
                              env=env, cwd=Path(__file__).resolve().parents[2]).returncode
    failures.clear()
    t0 = time.perf_counter()
    monte_carlo()
    real_data()
    speed()
    print(f"\nsystem calibration benchmark: {time.perf_counter() - t0:.0f} s, "
          f"{len(failures)} target(s) missed{': ' + ', '.join(failures) if failures else ''}")
    return 1 if failures else 0


if __name__ == "__main__":
    raise SystemExit(main())
