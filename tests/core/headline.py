"""The paper's device-calibration headline on simulated devices (shared by test and benchmark).

Six devices with clock offsets within +-5 ppm and delays X within +-1 ns; the true range bias
is the published APS011 curve (interpolated), the level falls 20 log10(d) from -61 dBm at
1 m; 3 cm of SS-TWR timing noise. A calibration campaign (every pair at several laser
distances) gives the bias shape and the delays; fresh exchanges at random distances in
1-30 m are then measured uncalibrated and calibrated, with SS-TWR (clock-corrected by eq. 7)
and DS-TWR.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations

import numpy as np

from app.core.ranging import clock
from app.core.ranging import twr

from tests.fixtures import synth
from app.core.ranging.devicecal import DeviceCalibration, calibrate_devices

NOISE_M = 0.03
RSSI_NOISE_DB = 0.25


@dataclass(frozen=True)
class Stats:
    mean_m: float
    sigma3_m: float
    n: int


@dataclass(frozen=True)
class Headline:
    uncalibrated_ss: Stats
    uncalibrated_ds: Stats
    calibrated_ss: Stats
    calibrated_ds: Stats
    calibration: DeviceCalibration
    devices: tuple
    delay_error_ns: float


def stats(err: np.ndarray) -> Stats:
    e = err[np.isfinite(err)]
    return Stats(float(np.mean(e)), float(3.0 * np.std(e)), int(len(e)))


def _campaign(devices, rng, stations, rounds, distance_of):
    """Exchanges of ``stations`` (pair index, distance) with ``rounds`` exchanges each."""
    init, resp, dist, start = [], [], [], []
    t = 1.0
    for (i, j), d in zip(stations, distance_of):
        ii, rr, ss = synth.pair_schedule(len(devices), [(i, j)], rounds, period_s=0.05, start_s=t)
        init.append(ii)
        resp.append(rr)
        start.append(ss)
        dist.append(np.full(len(ii), d))
        t = float(ss[-1]) + 0.5
    init, resp = np.concatenate(init), np.concatenate(resp)
    dist, start = np.concatenate(dist), np.concatenate(start)
    return synth.simulate_exchanges(
        devices, init, resp, dist, start, rng=rng, bias=synth.table_bias_m, noise_m=NOISE_M,
        rssi_noise_db=RSSI_NOISE_DB)


def _ranges(ex):
    iv = twr.exchange_intervals(ex.stamps(), 40)
    pair = np.array([f"{a}>{b}" for a, b in zip(ex.initiator, ex.responder)], dtype=object)
    ratio, source = clock.clock_ratios(iv, ex.stamps(), 40, "successive", pair=pair,
                                       time_s=ex.time_s)
    return twr.ranges(iv, ratio, source)


def run(seed: int = 2023, cal_rounds: int = 30, test_stations: int = 400,
        test_rounds: int = 20) -> Headline:
    """Simulate, calibrate and evaluate; sizes trade run time for sampling error."""
    rng = np.random.default_rng(seed)
    devices = synth.random_devices(6, rng, ppm=5.0, delay_ns=(-1.0, 1.0))
    pairs = list(combinations(range(len(devices)), 2))
    cal_d = np.geomspace(1.5, 28.0, 8)
    stations = [p for p in pairs for _ in cal_d]
    cal = _campaign(devices, rng, stations, cal_rounds, [d for _ in pairs for d in cal_d])
    cal_r = _ranges(cal)
    calib = calibrate_devices(cal.initiator, cal.responder, cal_r.ds_twr_m, cal.distance_m,
                              cal.rssi_dbm)
    truth = {dv.id: dv.delay_ns for dv in devices}
    delay_err = max(abs(calib.delays_ns[k] - v) for k, v in truth.items())

    pick = rng.integers(0, len(pairs), test_stations)
    test_st = [pairs[k] for k in pick]
    test_d = rng.uniform(1.0, 30.0, test_stations)
    ex = _campaign(devices, rng, test_st, test_rounds, test_d)
    r = _ranges(ex)
    d = ex.distance_m
    ss_cal = calib.correct(r.ss_twr_cfo_m, ex.rssi_dbm, ex.initiator, ex.responder) - d
    ds_cal = calib.correct(r.ds_twr_m, ex.rssi_dbm, ex.initiator, ex.responder) - d
    return Headline(stats(r.ss_twr_m - d), stats(r.ds_twr_m - d), stats(ss_cal), stats(ds_cal),
                    calib, devices, float(delay_err))


def table(h: Headline) -> str:
    """The result as a printable table."""
    lines = [f"{'':24s} {'mean [m]':>10s} {'3-sigma [m]':>12s} {'n':>7s}"]
    for name, s in (("SS-TWR uncalibrated", h.uncalibrated_ss), ("DS-TWR uncalibrated", h.uncalibrated_ds),
                    ("SS-TWR calibrated", h.calibrated_ss), ("DS-TWR calibrated", h.calibrated_ds)):
        lines.append(f"{name:24s} {s.mean_m:10.4f} {s.sigma3_m:12.4f} {s.n:7d}")
    lines.append("paper (Yudanto et al.)    0.15 -> 0.007 mean, 0.277 -> 0.103 3-sigma")
    return "\n".join(lines)
