"""``uwbc twr`` on the real Hanyang SS-TWR timestamps (DWM1001, channel 5, 32-bit stamps).

The logged Distance is SS-TWR corrected by the firmware with the receiver's carrier-integrator
clock offset k: d = c TICK (rtd_init - rtd_resp (1 - k)) / 2, k not logged. ``uwbc twr`` gets
the clock ratio from successive exchanges instead: the Poll-to-Poll interval seen by the
responder (poll_rx increments) over the one seen by the initiator (poll_tx increments).
Those intervals (~166 ms) span about 2.5 wraps of the 32-bit counter; the host timestamps
count the wraps. Measured (LOS, 385 files, 34 414 exchanges):

- eq. 1 alone is 10.8 cm (median over files) away from the logged range;
- eq. 7 with the successive-exchange ratio is 2.3 cm away (95 % of files within 8 cm);
- the two clock offsets differ by 0.14 ppm (median; 95 % within 0.48 ppm): the carrier
  integrator is a noisy one-frame estimate (0.07 ppm per frame, which is the 1.2 cm of row
  scatter between the two ranges) with a bias of a few tenths of a ppm, while 166 ms of
  counter is exact to 0.001 ppm.
- against the laser truth, the firmware's per-file error correlates with the clock offset
  (r = 0.44), ours does not (r = -0.04): the remaining difference is the firmware's;
- the host clock is 23 ms short per 166 ms interval, and the laser truth confirms the wrap
  count it gives.
"""

import csv

import numpy as np
import pytest

from app.core.ranging import clock
from app.core.ranging import twr
from app.core.ranging.bias import fit_bias
from app.core.ranging.constants import SPEED_OF_LIGHT_AIR_M_S as C
from app.core.ranging.constants import TICK_S
from tests.core.hanyang_data import load_static
from tests.helpers import run_uwbc


@pytest.fixture(scope="module")
def los_twr(realdata, tmp_path_factory):
    files = load_static(realdata, "LOS")
    folder = tmp_path_factory.mktemp("hanyang")
    src, out = folder / "exchanges.csv", folder / "ranges.csv"
    with src.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["initiator", "responder", "time_s", "poll_tx", "poll_rx", "resp_tx", "resp_rx",
                    "logged_m", "file"])
        for k, f in enumerate(files):
            r = f.rows
            for i in range(len(f)):
                w.writerow(["T", f"A{f.anchor_height_cm:g}/{f.horizontal_m:g}", repr(float(r["time_s"][i])),
                            int(r["poll_tx"][i]), int(r["poll_rx"][i]), int(r["resp_tx"][i]),
                            int(r["resp_rx"][i]), repr(float(r["distance_m"][i])), k])
    proc = run_uwbc("-v", "twr", src, "-o", out)
    assert proc.returncode == 0, proc.stderr
    assert "signed int32" in proc.stderr  # the automatic counter choice says why
    with out.open() as fh:
        rows = list(csv.DictReader(fh))
    return files, rows


def _col(rows, name):
    return np.array([float(r[name]) if r[name] != "" else np.nan for r in rows])


def test_every_exchange_gets_a_clock_ratio_from_successive_exchanges(los_twr):
    files, rows = los_twr
    assert len(rows) == sum(len(f) for f in files) > 30000
    sources = [r["ratio_source"] for r in rows]
    assert sources.count("successive") == len(rows)
    assert all(r["ds_twr_m"] == "" for r in rows)  # no Final in SS-TWR logs


def test_clock_corrected_ss_twr_recovers_the_logged_ranges(los_twr):
    files, rows = los_twr
    file_id = _col(rows, "file").astype(int)
    logged, ss, cfo = _col(rows, "logged_m"), _col(rows, "ss_twr_m"), _col(rows, "ss_twr_cfo_m")
    ss_off = np.array([np.median(np.abs(ss - logged)[file_id == k]) for k in range(len(files))])
    cfo_off = np.array([np.median((cfo - logged)[file_id == k]) for k in range(len(files))])
    row_scatter = np.array([np.std((cfo - logged)[file_id == k]) for k in range(len(files))])
    assert np.median(ss_off) > 0.05  # eq. 1 is not what the firmware logs
    assert np.median(np.abs(cfo_off)) < 0.03
    assert np.quantile(np.abs(cfo_off), 0.95) < 0.09
    assert np.max(np.abs(cfo_off)) < 0.15
    assert np.median(row_scatter) < 0.015  # the carrier integrator's per-frame noise


def test_clock_offset_agrees_with_the_firmwares_carrier_estimate_to_a_fraction_of_a_ppm(los_twr):
    files, rows = los_twr
    file_id = _col(rows, "file").astype(int)
    ours = _col(rows, "responder_ppm")
    rtd_init = np.concatenate([f.rows["rtd_init"] for f in files]).astype(float)
    rtd_resp = np.concatenate([f.rows["rtd_resp"] for f in files]).astype(float)
    logged = _col(rows, "logged_m")
    # the offset k the firmware applied: logged = c TICK (rtd_init - rtd_resp (1 - k)) / 2
    k_fw = (2 * logged / (C * TICK_S) - rtd_init + rtd_resp) / rtd_resp * 1e6
    assert 0.3 < np.median(np.abs(ours)) < 3.0  # these crystals are within a few ppm
    per_file = np.array([np.median((ours - k_fw)[file_id == k]) for k in range(len(files))])
    assert np.median(np.abs(per_file)) < 0.2
    assert np.quantile(np.abs(per_file), 0.95) < 0.6


def test_the_remaining_difference_is_the_firmware_estimate_not_ours(los_twr):
    files, rows = los_twr
    file_id = _col(rows, "file").astype(int)
    logged, cfo, ppm = _col(rows, "logged_m"), _col(rows, "ss_twr_cfo_m"), _col(rows, "responder_ppm")
    true = np.array([f.true_m for f in files])
    rssi = np.array([np.median(f.rows["rssi_dbm"]) for f in files])
    med = lambda v: np.array([np.median(v[file_id == k]) for k in range(len(files))])  # noqa: E731
    offset = med(ppm)
    corr = {}
    for name, rng in (("firmware", med(logged)), ("ours", med(cfo))):
        # remove what the received level explains (the RSSI bias), then correlate the rest
        # with the clock offset: a wrong clock correction leaves an error proportional to it
        resid = fit_bias(rssi, rng - true, loss="linear").residuals_m
        corr[name] = np.corrcoef(resid, offset)[0, 1]
    assert corr["firmware"] > 0.3
    assert abs(corr["ours"]) < 0.2


def test_the_wrap_count_taken_from_host_time_is_the_one_the_laser_truth_confirms(realdata):
    """Host intervals are ~144 ms, counter intervals 31.66 ms mod 67.1 ms: 166 ms (two wraps)
    is the nearest reading, 23 ms off (under the 27 ms limit). Counting one wrap fewer or
    more per interval changes the clock ratio, and makes the clock-corrected ranges worse
    against the laser truth, with an error that follows the clock offset."""
    files = load_static(realdata, "LOS")
    wrap_s = 2**32 * TICK_S
    rms, corr = {}, {}
    for shift in (-1, 0, 1):
        med, ppm, rssi, true = [], [], [], []
        for f in files:
            stamps = {k: f.rows[k] for k in ("poll_tx", "poll_rx", "resp_tx", "resp_rx")}
            iv = twr.exchange_intervals(stamps, 32)
            # moving each host time by `shift` wraps per row moves each interval's count by one
            host = f.rows["time_s"] + np.arange(len(f)) * shift * wrap_s
            r = twr.ranges(iv, clock.successive_ratio(stamps, 32, time_s=host))
            med.append(np.nanmedian(r.ss_twr_cfo_m))
            ppm.append(np.nanmedian(r.responder_ppm))
            rssi.append(np.median(f.rows["rssi_dbm"]))
            true.append(f.true_m)
        resid = fit_bias(np.array(rssi), np.array(med) - np.array(true), loss="linear").residuals_m
        rms[shift] = float(np.sqrt(np.mean(resid**2)))
        corr[shift] = float(np.corrcoef(resid, ppm)[0, 1])
    # measured: rms 0.061 / 0.040 / 0.047 m, correlation +0.77 / -0.04 / -0.44
    assert rms[0] < rms[-1] and rms[0] < rms[1]
    assert abs(corr[0]) < 0.2 < min(abs(corr[-1]), abs(corr[1]))
