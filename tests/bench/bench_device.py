"""Device calibration benchmarks: vectorised TWR speed, the paper's headline, real LOS bias.

1. ``twr`` on 1 000 000 exchanges, vectorised, against a plain Python loop over the same
   exchanges in the same run (target: >= 50x), with a check that both agree. The loop does
   the same work as the vectorised path: the four intervals with the 40-bit wrap, eq. 2,
   eq. 1, the Final's clock ratio checked against +-100 ppm (NaN and source "none"
   outside it), eq. 7 and the ppm, and returns the same five columns as arrays.
2. The paper's headline on simulated devices (tests/core/headline.py): calibrated SS-TWR
   and DS-TWR mean <= 0.007 m and 3-sigma <= 0.10 m.
3. The tanh bias model on the real Hanyang LOS data, fitted on some distances and tested
   on the others: before/after mean and 3-sigma (target: 3-sigma reduced, |mean| < 0.02 m).
"""

from __future__ import annotations

import time

import numpy as np

from app.core.ranging import bias
from app.core.ranging import twr

from tests.fixtures import synth
from app.core.ranging.constants import SPEED_OF_LIGHT_AIR_M_S, TICK_S
from tests.conftest import shared_dir
from tests.core import headline
from tests.core.hanyang_data import load_static

N_EXCHANGES = 1_000_000
SPEEDUP_TARGET = 50.0


def _python_loop(stamps: dict[str, list[int]], bits: int = 40):
    """The same ranges one exchange at a time, in plain Python: the same checks and the same
    output columns (arrays) as :func:`twr.ranges_from_stamps`."""
    mask = (1 << bits) - 1
    c = SPEED_OF_LIGHT_AIR_M_S
    lo, hi = 1.0 - twr.MAX_RELATIVE_PPM * twr.PPM, 1.0 + twr.MAX_RELATIVE_PPM * twr.PPM
    nan = float("nan")
    out, source = [], []
    for ptx, prx, rtx, rrx, ftx, frx in zip(stamps["poll_tx"], stamps["poll_rx"], stamps["resp_tx"],
                                            stamps["resp_rx"], stamps["final_tx"], stamps["final_rx"]):
        ra = float((rrx - ptx) & mask)
        db = float((rtx - prx) & mask)
        da = float((ftx - rrx) & mask)
        rb = float((frx - rtx) & mask)
        ds = (ra * rb - da * db) / (ra + rb + da + db) * TICK_S * c
        ss = 0.5 * (ra - db) * TICK_S * c
        ratio = (rb + db) / (ra + da)
        if lo <= ratio <= hi:
            cfo = 0.5 * (ra - db / ratio) * TICK_S * c
            out.append((ds, ss, cfo, (ratio - 1.0) * 1e6))
            source.append(twr.SOURCE_FINAL)
        else:  # an implausible clock ratio: no eq. 7 range, as the vectorised path
            out.append((ds, ss, nan, nan))
            source.append(twr.SOURCE_NONE)
    return np.array(out), np.array(source, dtype=np.int8)


def _vectorised(stamps: dict[str, np.ndarray], bits: int = 40):
    return twr.ranges_from_stamps(stamps, bits, use_final=True)


def bench_speed() -> bool:
    rng = np.random.default_rng(1)
    devs = synth.random_devices(8, rng)
    init = rng.integers(0, 8, N_EXCHANGES)
    resp = (init + rng.integers(1, 8, N_EXCHANGES)) % 8
    ex = synth.simulate_exchanges(devs, init, resp, rng.uniform(1, 50, N_EXCHANGES),
                                  np.sort(rng.uniform(1, 5000, N_EXCHANGES)), rng=rng, noise_m=0.03)
    stamps = ex.stamps()
    best = np.inf
    for _ in range(10):  # best of several runs: the machine is shared
        t0 = time.perf_counter()
        fast = _vectorised(stamps)
        best = min(best, time.perf_counter() - t0)
    as_lists = {k: v.tolist() for k, v in stamps.items()}
    loop = np.inf
    for _ in range(2):
        t0 = time.perf_counter()
        slow, slow_source = _python_loop(as_lists)
        loop = min(loop, time.perf_counter() - t0)
    same_source = bool(np.array_equal(fast.ratio_source, slow_source))
    same_ds = bool(np.array_equal(fast.ds_twr_m, slow[:, 0]))
    same_source &= bool(np.array_equal(np.isnan(fast.ss_twr_cfo_m), np.isnan(slow[:, 2])))
    agree = max(float(np.max(np.abs(fast.ss_twr_m - slow[:, 1]))),
                float(np.nanmax(np.abs(fast.ss_twr_cfo_m - slow[:, 2]))),
                float(np.nanmax(np.abs(fast.responder_ppm - slow[:, 3])) * 1e-6))
    ratio = loop / best
    print(f"twr on {N_EXCHANGES:,} exchanges (DS, SS, eq. 7, ppm; 40-bit wrap), best of 10 / 2 runs")
    print(f"  {'vectorised (numpy)':28s} {best:8.3f} s   {best / N_EXCHANGES * 1e9:7.1f} ns/exchange")
    print(f"  {'plain Python loop':28s} {loop:8.3f} s   {loop / N_EXCHANGES * 1e9:7.1f} ns/exchange")
    print(f"  {'speed-up':28s} {ratio:8.1f} x   (target >= {SPEEDUP_TARGET:g} x)")
    print(f"  ds_twr_m bit for bit equal: {same_ds}; other columns agree to {agree:.1e} m; "
          f"ratio sources equal: {same_source}")
    print("  (the loop does the vectorised path's work: ratio check, source column, arrays out)")
    return ratio >= SPEEDUP_TARGET and same_ds and same_source and agree < 1e-9


def bench_headline() -> bool:
    t0 = time.perf_counter()
    h = headline.run(seed=2023, cal_rounds=40, test_stations=1000, test_rounds=20)
    print("\nPaper headline, simulated: 6 devices, clocks within +-5 ppm, X within +-1 ns, "
          "APS011 bias curve, 3 cm noise")
    print(headline.table(h))
    print(f"  ({time.perf_counter() - t0:.1f} s; delays absorb the curve's offset from the tanh: "
          f"max |X - truth| {h.delay_error_ns:.3f} ns)")
    ok = all(abs(s.mean_m) <= 0.007 and s.sigma3_m <= 0.10 for s in (h.calibrated_ss, h.calibrated_ds))
    print(f"  target: calibrated mean <= 0.007 m and 3-sigma <= 0.10 m: {'met' if ok else 'MISSED'}")
    return ok


def bench_real_bias() -> bool:
    files = load_static(shared_dir() / "realdata", "LOS")
    rssi = np.concatenate([f.rows["rssi_dbm"] for f in files])
    err = np.concatenate([f.rows["distance_m"] - f.true_m for f in files])
    dist = np.concatenate([np.full(len(f), f.horizontal_m) for f in files])
    train = np.isin(dist % 8, (0, 2))
    test = ~train
    fit = bias.fit_bias(rssi[train], err[train])
    after = err[test] - bias.bias_m(rssi[test], fit.coefficients)
    c = fit.coefficients
    print("\nReal data: Hanyang outdoor LOS (DWM1001, ch 5), range error = logged - laser truth")
    print(f"  fitted on {train.sum()} samples at {np.unique(dist[train]).astype(int).tolist()} m")
    print(f"  a1={c.a1:.4f} m a2={c.a2:.4f} /dB a3={c.a3:.2f} dB a4={c.a4:.4f} m, rms {fit.rms_m:.4f} m")
    print(f"  tested on {test.sum()} samples at the other distances")
    print(f"  {'':16s} {'mean [m]':>10s} {'3-sigma [m]':>12s}")
    print(f"  {'before':16s} {err[test].mean():10.4f} {3 * err[test].std():12.4f}")
    print(f"  {'after':16s} {after.mean():10.4f} {3 * after.std():12.4f}")
    return 3 * after.std() < 3 * err[test].std() and abs(after.mean()) < 0.02


def main() -> int:
    results = {"speed": bench_speed(), "headline": bench_headline(), "real bias": bench_real_bias()}
    missed = [k for k, ok in results.items() if not ok]
    if missed:
        print(f"\nmissed: {', '.join(missed)}")
    return 1 if missed else 0


if __name__ == "__main__":
    raise SystemExit(main())
