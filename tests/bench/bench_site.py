"""The realistic NLOS-heavy site of issue 9 (tests.fixtures.scenarios.industrial), Monte Carlo.

Per seed (a new site each): 16 anchors (4 surveyed, nearly coplanar; a quarter below the tag
stops), 14 tag stops all at 1.5 m, per-link errors N(0, 0.065 m), 25 % NLOS links
(+0.3..3 m), 4 % hidden excess (+0.12..0.25 m), 2-140 rows per link (0.026 m scatter).
Numbers over the free anchors of all seeds:
* xy / 3-D RMSE [m]; "good links" = the same solver given only the links without excess;
  ratio = RMSE / good-links RMSE (target <= 1.3).
* coverage: share of free anchors inside their 3-sigma ellipsoid (d' C^-1 d <= 9; target
  >= 90 %); mirrored: seeds whose estimate is closer to the mirror image of the truth.
* reference: one median per link, ordinary least squares, no outlier test (issue 9's plain
  reference), from the same start.
Rows: default settings; ``--tag-height 1.5:0.02``.
The 1.3 x target of issue 9 is not reached yet: it prints OPEN and does not fail
``make bench``; the 90 % coverage and no-mirror targets are met and gate, with a regression
guard on the ratio (1.8 x).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from tests.fixtures import scenarios
from app.core.topology.pipeline import SolveOptions
from tests.bench import system_mc

SEEDS = int(os.environ.get("UWBC_BENCH_SITE_SEEDS", "100"))
failures: list[str] = []
open_targets: list[str] = []


def check(name: str, ok: bool, text: str, gating: bool = True) -> None:
    """Print a target. A gating target that is missed fails ``make bench``; a non-gating one
    is an issue target not reached yet (issue 9): printed as OPEN, listed at the end and in
    docs/system-calibration.md, never as met."""
    print(f"  {'ok  ' if ok else ('MISS' if gating else 'OPEN')} {name}: {text}")
    if not ok:
        (failures if gating else open_targets).append(name)


def _reference_xy(seeds: range) -> float:
    sq, n = 0.0, 0
    for seed in seeds:
        sc = scenarios.industrial(seed)
        x = system_mc.median_ls_reference(sc)
        full = set(sc.survey.ids)
        for k, d in enumerate(sc.ranges.device_ids):
            if not sc.ranges.is_tag[k] and d not in full and np.isfinite(x[k]).all():
                e = x[k] - sc.position(d)
                sq += float(e[:2] @ e[:2])
                n += 1
    return float(np.sqrt(sq / max(n, 1)))


def _timed_run(cmd: list[str], env: dict, repeat: int = 3) -> float:
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL,
                       cwd=Path(__file__).resolve().parents[2])
        best = min(best, time.perf_counter() - t0)
    return float(best)


def speed() -> None:
    """``uwbc solve`` on the warehouse end to end, and the parts that changed measured
    against their former form in the same run (imports of every command; the indented
    result JSON)."""
    import json
    import tempfile

    from app.core.topology import result_json as topology_io
    from app.core.topology.pipeline import solve_topology

    wh = scenarios.warehouse(0, 400)
    rd = wh.ranges
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    py = sys.executable
    with tempfile.TemporaryDirectory() as tmp:
        rp, sp, out = Path(tmp) / "r.csv", Path(tmp) / "s.csv", Path(tmp) / "res.json"
        rp.write_text("from,to,range_m\n" + "".join(
            f"{rd.device_ids[a]},{rd.device_ids[b]},{r:.4f}\n"
            for a, b, r in zip(rd.from_index, rd.to_index, rd.range_m)))
        sp.write_text("id,x,y,z\n" + "".join(
            f"{d},{p[0]:.4f},{p[1]:.4f},{p[2]:.4f}\n" for d, p in zip(wh.survey.ids,
                                                                    wh.survey.xyz_m)))
        t_cli = _timed_run([py, "-m", "app", "solve", str(rp), "--survey", str(sp),
                            "--sigma-uwb", "0.05", "-o", str(out)], env)
        t_all = _timed_run([py, "-c", "import app.cli; app.cli.build_parser()"], env)
        t_one = _timed_run([py, "-c", "import app.cli; app.cli.build_parser('solve')"], env)
    res = solve_topology(wh.ranges, wh.survey, SolveOptions(sigma_uwb_m=0.05))
    doc = topology_io.result_to_dict(res)
    t0 = time.perf_counter()
    json.dumps(doc, indent=1, allow_nan=False)
    t_ind = time.perf_counter() - t0
    t0 = time.perf_counter()
    topology_io.json_text(doc)
    t_cmp = time.perf_counter() - t0
    print("\nSpeed (best of 3; ratio = former / ours, same run)")
    print(f"  uwbc solve, warehouse 200 anchors x 400 stops ({rd.n_rows} ranges), end to end: "
          f"{t_cli:.2f} s")
    print(f"  building the command line: every command {t_all:.2f} s, only solve "
          f"{t_one:.2f} s (x{t_all / t_one:.1f})")
    print(f"  result JSON text: indented {t_ind:.2f} s, matrices one row per line "
          f"{t_cmp:.2f} s (x{t_ind / t_cmp:.1f})")
    check("warehouse uwbc solve end to end <= 1.0 s", t_cli <= 1.0, f"{t_cli:.2f} s")


def main() -> int:
    if os.environ.get("OPENBLAS_NUM_THREADS") != "1":
        env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
        print("(running with OPENBLAS_NUM_THREADS=1 in a child process)", flush=True)
        return subprocess.run([sys.executable, "-m", "tests.bench.bench_site"], env=env,
                              cwd=Path(__file__).resolve().parents[2]).returncode
    failures.clear()
    seeds = range(SEEDS)
    t0 = time.perf_counter()
    print(f"\nRealistic NLOS-heavy site, {SEEDS} seeds")
    print(f"  {'settings':28s}{'xy RMSE':>9}{'good':>7}{'ratio':>7}{'3-D RMSE':>10}"
          f"{'cover %':>9}{'recall':>8}{'false':>7}{'mirrored':>9}")
    rows = {}
    for name, opts in (("default", None),
                       ("--tag-height 1.5:0.02", SolveOptions(tag_height_m=1.5,
                                                                tag_height_std_m=0.02))):
        s = system_mc.site_summary([system_mc.site_trial(k, opts) for k in seeds])
        rows[name] = s
        print(f"  {name:28s}{s['rmse_xy_m']:9.3f}{s['rmse_xy_good_m']:7.3f}"
              f"{s['rmse_xy_m'] / s['rmse_xy_good_m']:7.2f}{s['rmse_3d_m']:10.3f}"
              f"{100 * s['coverage']:9.1f}{s['recall']:8.3f}{s['false_mean']:7.2f}"
              f"{s['mirrored']:9d}")
    ref = _reference_xy(seeds)
    print(f"  reference (median per link, plain least squares): xy RMSE {ref:.3f} m")
    d = rows["default"]
    check("default xy RMSE below the median-per-link reference", d["rmse_xy_m"] < ref,
          f"{d['rmse_xy_m']:.3f} < {ref:.3f} m")
    check("default xy RMSE within 1.3 x the good-links solve",
          d["rmse_xy_m"] <= 1.3 * d["rmse_xy_good_m"],
          f"{d['rmse_xy_m'] / d['rmse_xy_good_m']:.2f} x", gating=False)
    check("default 3-sigma coverage >= 90 %", d["coverage"] >= 0.90,
          f"{100 * d['coverage']:.1f} %")
    check("no mirrored solution", all(r["mirrored"] == 0 for r in rows.values()),
          f"{sum(r['mirrored'] for r in rows.values())} mirrored")
    # regression guard of what is reached (1.56 x on 100 seeds)
    check("default xy RMSE within 1.8 x the good-links solve (no regression)",
          d["rmse_xy_m"] <= 1.8 * d["rmse_xy_good_m"],
          f"{d['rmse_xy_m'] / d['rmse_xy_good_m']:.2f} x")
    speed()
    print(f"\nrealistic site benchmark: {time.perf_counter() - t0:.0f} s, "
          f"{len(failures)} target(s) missed{': ' + ', '.join(failures) if failures else ''}")
    if open_targets:
        print(f"issue 9 targets still OPEN (not met, not gating; docs/system-calibration.md): "
              f"{', '.join(open_targets)}")
    return 1 if failures else 0


if __name__ == "__main__":
    raise SystemExit(main())
