"""Received power from DW1000 diagnostics, checked against the levels a real logger reported."""

import numpy as np
import pytest

from app.core.ranging import power
from app.errors import InputError
from tests.core.hanyang_data import load_static


def _los_rows(realdata):
    files = load_static(realdata, "LOS")
    return {k: np.concatenate([f.rows[k] for f in files])
            for k in ("cir_power", "rx_pacc", "rssi_dbm", "fp_dbm", "fp_amp1", "fp_amp2", "fp_amp3")}


def test_rx_level_reproduces_the_hanyang_rssi_from_cir_power_and_rxpacc(realdata):
    r = _los_rows(realdata)
    level = power.rx_level_dbm(r["cir_power"], r["rx_pacc"], prf_mhz=64)
    diff = np.abs(level - r["rssi_dbm"])
    assert len(diff) > 30000
    # the logger rounds to 0.01 dB and uses the raw RXPACC
    assert np.quantile(diff, 0.999) < 0.006


def test_first_path_level_formula_matches_the_logger_once_its_amplitude_mix_up_is_known(realdata):
    """The manual's formula with the logged F1, F2, F3 does not give the logged RSSI_fp; with
    F2 in place of F3 it does to the logger's rounding: the logger computed F1^2 + 2 F2^2."""
    r = _los_rows(realdata)
    as_manual = power.first_path_level_dbm(r["fp_amp1"], r["fp_amp2"], r["fp_amp3"], r["rx_pacc"], 64)
    as_logger = power.first_path_level_dbm(r["fp_amp1"], r["fp_amp2"], r["fp_amp2"], r["rx_pacc"], 64)
    assert np.median(np.abs(as_manual - r["fp_dbm"])) > 0.1
    assert np.quantile(np.abs(as_logger - r["fp_dbm"]), 0.99) < 0.006


def test_levels_follow_the_manual_constants():
    # C 2^17 / N^2 = 10^(x/10) chosen so that the level is exactly -80 dBm at 64 MHz PRF
    n = 128.0
    c = 10 ** ((121.74 - 80.0) / 10) * n**2 / 2**17
    assert power.rx_level_dbm(c, n, 64) == pytest.approx(-80.0)
    assert power.rx_level_dbm(c, n, 16) == pytest.approx(-80.0 + 121.74 - 113.77)
    f = np.sqrt(10 ** ((121.74 - 90.0) / 10) * n**2 / 3)
    assert power.first_path_level_dbm(f, f, f, n, 64) == pytest.approx(-90.0)
    assert np.isnan(power.rx_level_dbm(0, n, 64))
    with pytest.raises(InputError, match="PRF 32"):
        power.rx_level_dbm(c, n, 32)


def test_rxpacc_correction_only_where_the_count_is_unsaturated():
    n = np.array([120, 120, 200])
    nosat = np.array([120, 118, 200])
    assert power.corrected_pacc(n, nosat, data_rate_kbps=6800).tolist() == [115, 120, 195]
    assert power.corrected_pacc(n, None, data_rate_kbps=110, sfd="decawave").tolist() == [38, 38, 118]
    with pytest.raises(InputError, match="SFD"):
        power.corrected_pacc(n, nosat, data_rate_kbps=6800, sfd="custom")


def test_linear_regime_limits_depend_on_the_prf():
    assert power.in_linear_regime([-85.0, -83.0], 64).tolist() == [True, False]
    assert power.in_linear_regime([-85.0, -87.0], 16).tolist() == [False, True]
    ok = power.check_linear_regime([-88, -90, -86], 64)
    assert ok.ok and ok.n_outside == 0
    bad = power.check_linear_regime([-88, -80.5, -86], 64, what="pairs")
    assert not bad.ok and bad.n_outside == 1 and bad.strongest_dbm == -80.5
    assert "-84 dBm" in bad.message and "pairs" in bad.message


def test_nlos_suspected_from_the_gap_between_rx_and_first_path_levels():
    assert power.nlos_suspected([-80.0, -80.0], [-82.0, -93.0]).tolist() == [False, True]
