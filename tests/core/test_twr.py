"""TWR equations against the physical exchange generator and an independent scalar replica.

The generator (tests.fixtures.synth) simulates clocks, hardware delays and wrap; the closed-form
error models of eq. 3, 4, 7, 11 and 12 must predict what it produces. Both are independent,
so agreement checks both.
"""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.core.ranging import clock
from app.core.ranging import twr

from tests.fixtures import synth
from app.core.ranging.constants import SPEED_OF_LIGHT_AIR_M_S as C
from app.core.ranging.constants import TICK_S, WRAP_40
from app.core.ranging.timestamps import low_bits

QUANT_M = 0.006  # integer timestamps: about one tick (4.7 mm) of range at worst


def _exchanges(ppm_a, ppm_b, xa=(0.0, 0.0), xb=(0.0, 0.0), d=10.0, n=2000, seed=0, **kw):
    rng = np.random.default_rng(seed)
    devs = (synth.SimDevice("A", ppm_a, *xa, phase_ticks=rng.uniform(0, WRAP_40)),
            synth.SimDevice("B", ppm_b, *xb, phase_ticks=rng.uniform(0, WRAP_40)))
    ex = synth.simulate_exchanges(devs, np.zeros(n, int), np.ones(n, int), np.full(n, d),
                                  np.linspace(1.0, 200.0, n), rng=rng, **kw)
    return ex, twr.exchange_intervals(ex.stamps(), 40)


def test_one_ppm_on_a_one_ms_reply_is_15_cm_of_ss_twr_error():
    # dw1000-facts: 1 ppm difference x 1 ms reply delay -> 0.5 ns of ToF -> 15 cm
    err_m = twr.ss_twr_cfo_error_s(0.0, 1e-3, 1.0, 0.0) * C
    assert err_m == pytest.approx(0.1499, abs=1e-3)


def test_eq3_predicts_the_generated_ss_twr_error_from_clock_offsets():
    ex, iv = _exchanges(4.0, -3.0)
    measured = twr.tof_to_m(twr.ss_twr_tof(iv.round_a, iv.reply_b))
    tof = ex.distance_m / C
    predicted = ex.distance_m + twr.ss_twr_cfo_error_s(tof, ex.reply_b_s, 4.0, -3.0) * C
    assert np.abs(measured - ex.distance_m).mean() > 0.3  # 7 ppm over ~0.65 ms: a large error
    assert np.max(np.abs(measured - predicted)) < QUANT_M


def test_eq4_predicts_the_small_ds_twr_clock_error_and_eq7_removes_the_reply_term():
    ex, iv = _exchanges(15.0, 12.0, d=300.0)  # long range and large offsets make eq. 4 visible
    tof = ex.distance_m / C
    ds = twr.tof_to_m(twr.ds_twr_tof(iv.round_a, iv.reply_b, iv.reply_a, iv.round_b))
    eq4 = twr.ds_twr_cfo_error_s(tof, 15.0, 12.0) * C
    assert eq4[0] == pytest.approx(300.0 * 13.5e-6)  # 4 mm
    assert abs(np.mean(ds - ex.distance_m - eq4)) < 3e-4
    f_ab = clock.clock_factor(iv.round_a, iv.reply_a, iv.round_b, iv.reply_b)
    cfo = twr.tof_to_m(twr.ss_twr_cfo_tof(iv.round_a, iv.reply_b, f_ab))
    eq7 = twr.ss_twr_cfo_calibrated_error_s(tof, 15.0) * C
    assert abs(np.mean(cfo - ex.distance_m - eq7)) < 3e-4


def test_eq11_and_eq12_predict_the_generated_hardware_delay_error():
    xa, xb = (0.7, 0.5), (-0.2, 0.6)  # X_A = 1.2 ns, X_B = 0.4 ns
    # small clock offsets so that the tick rounding differs from exchange to exchange
    ex, iv = _exchanges(0.3, -0.2, xa, xb)
    ss = twr.tof_to_m(twr.ss_twr_tof(iv.round_a, iv.reply_b))
    ds = twr.tof_to_m(twr.ds_twr_tof(iv.round_a, iv.reply_b, iv.reply_a, iv.round_b))
    eq3 = twr.ss_twr_cfo_error_s(ex.distance_m / C, ex.reply_b_s, 0.3, -0.2) * C
    eq11 = twr.ss_twr_hw_error_s(1.2e-9, 0.4e-9) * C
    eq12 = twr.ds_twr_hw_error_s(iv.round_a, iv.reply_b, iv.reply_a, iv.round_b, 1.2e-9, 0.4e-9) * C
    assert eq11 == pytest.approx(0.2398, abs=1e-3)
    assert np.max(np.abs(ss - ex.distance_m - eq3 - eq11)) < QUANT_M
    assert abs(np.mean(ss - ex.distance_m - eq3 - eq11)) < 2e-4
    assert np.max(np.abs(ds - ex.distance_m - eq12)) < QUANT_M
    assert abs(np.mean(ds - ex.distance_m - eq12)) < 2e-4


def test_rssi_bias_added_to_each_arrival_lengthens_the_range_by_the_bias():
    ex, iv = _exchanges(1.0, -1.0, bias=lambda rsl: np.full(len(rsl), 0.08))
    ds = twr.tof_to_m(twr.ds_twr_tof(iv.round_a, iv.reply_b, iv.reply_a, iv.round_b))
    assert np.mean(ds - ex.distance_m) == pytest.approx(0.08, abs=5e-4)


def _decawave_ds(poll_tx, poll_rx, resp_tx, resp_rx, final_tx, final_rx, integer=False):
    """Scalar replica of Decawave's DS-TWR responder arithmetic on 32-bit stamps."""
    m = 0xFFFFFFFF
    ra = float((resp_rx - poll_tx) & m)
    rb = float((final_rx - resp_tx) & m)
    da = float((final_tx - resp_rx) & m)
    db = float((resp_tx - poll_rx) & m)
    tof = (ra * rb - da * db) / (ra + rb + da + db)
    if integer:
        tof = float(int(tof))  # the int64 cast of firmware that keeps whole ticks
    return tof * (1.0 / 499.2e6 / 128.0) * 299702547.0


@pytest.mark.parametrize("bits", [32, 40])
def test_ds_twr_is_bit_for_bit_the_firmware_arithmetic(bits):
    ex, _ = _exchanges(3.3, -4.1, (0.3, 0.2), (0.1, 0.4), n=300, noise_m=0.03)
    stamps = ex.stamps()
    if bits == 32:
        stamps = {k: low_bits(v, 32, signed=True) for k, v in stamps.items()}
    iv = twr.exchange_intervals(stamps, bits)
    ours = twr.tof_to_m(twr.ds_twr_tof(iv.round_a, iv.reply_b, iv.reply_a, iv.round_b))
    ref = [_decawave_ds(*(int(ex.stamps()[k][i]) for k in
                          ("poll_tx", "poll_rx", "resp_tx", "resp_rx", "final_tx", "final_rx")))
           for i in range(len(ex))]
    assert np.array_equal(ours, np.array(ref))
    fast = twr.ranges_from_stamps(stamps, bits).ds_twr_m
    assert np.array_equal(fast, np.array(ref))
    cut = twr.ranges_from_stamps(stamps, bits, integer_tof=True).ds_twr_m
    ref_cut = [_decawave_ds(*(int(ex.stamps()[k][i]) for k in
                              ("poll_tx", "poll_rx", "resp_tx", "resp_rx", "final_tx", "final_rx")),
                            integer=True) for i in range(len(ex))]
    assert np.array_equal(cut, np.array(ref_cut))
    assert 0 < np.max(np.abs(cut - ours)) < 0.0047


def test_ranges_without_the_final_keep_ss_twr_and_leave_ds_twr_empty():
    ex, _ = _exchanges(2.0, 1.0, n=10)
    missing = {"final_tx": np.arange(10) % 2 == 0, "final_rx": np.zeros(10, bool)}
    iv = twr.exchange_intervals(ex.stamps(), 40, missing)
    out = twr.ranges(iv, clock.final_ratio(iv), None)
    assert np.isnan(out.ds_twr_m[::2]).all() and np.isfinite(out.ds_twr_m[1::2]).all()
    assert np.isfinite(out.ss_twr_m).all()
    assert np.isnan(out.responder_ppm[::2]).all()
    assert list(out.ratio_source_labels[:2]) == ["", "given"]


@settings(max_examples=60, deadline=None)
@given(ppm_a=st.floats(-20, 20), ppm_b=st.floats(-20, 20), d=st.floats(0.5, 150.0),
       phase_a=st.floats(0, 1), phase_b=st.floats(0, 1), bits=st.sampled_from([32, 40]),
       seed=st.integers(0, 2**16))
def test_any_clock_offsets_and_wrap_positions_give_the_true_ppm_and_range(
        ppm_a, ppm_b, d, phase_a, phase_b, bits, seed):
    rng = np.random.default_rng(seed)
    # phases close to the end of the counter make exchanges straddle the 40-bit wrap
    devs = (synth.SimDevice("A", ppm_a, phase_ticks=WRAP_40 * (1 - 1e-4 * phase_a)),
            synth.SimDevice("B", ppm_b, phase_ticks=WRAP_40 * phase_b))
    ex = synth.simulate_exchanges(devs, np.zeros(8, int), np.ones(8, int), np.full(8, d),
                                  np.linspace(0.0, 0.002, 8), rng=rng)
    stamps = ex.stamps() if bits == 40 else {k: low_bits(v, 32, signed=True)
                                             for k, v in ex.stamps().items()}
    iv = twr.exchange_intervals(stamps, bits)
    out = twr.ranges(iv, clock.final_ratio(iv), None)
    truth_ppm = ((1 + ppm_b * 1e-6) / (1 + ppm_a * 1e-6) - 1) * 1e6
    assert np.max(np.abs(out.responder_ppm - truth_ppm)) < 0.05  # 1 tick over a ~1 ms window
    expected = d + twr.ds_twr_cfo_error_s(d / C, ppm_a, ppm_b) * C
    assert np.max(np.abs(out.ds_twr_m - expected)) < QUANT_M
    # eq. 7 with the exchange's own clock factor leaves only T eps_A
    expected_cfo = d + twr.ss_twr_cfo_calibrated_error_s(d / C, ppm_a) * C
    assert np.max(np.abs(out.ss_twr_cfo_m - expected_cfo)) < 2 * QUANT_M


def test_tick_is_the_dw1000_unit():
    assert TICK_S == pytest.approx(15.65e-12, rel=1e-3)
    assert twr.tof_to_m(1.0) == pytest.approx(0.00469, rel=1e-3)


def test_fast_path_gives_the_same_ranges_as_the_reference_path():
    ex, _ = _exchanges(3.0, -4.0, (0.2, 0.3), (0.1, 0.1), n=5000, noise_m=0.03)
    stamps = ex.stamps()
    missing = {"final_rx": np.arange(5000) % 7 == 0, "final_tx": np.zeros(5000, bool)}
    iv = twr.exchange_intervals(stamps, 40, missing)
    fallback = np.where(np.arange(5000) % 3 == 0, 1.0 + 7e-6, np.nan)
    ratio = np.where(iv.has_final, clock.final_ratio(iv), fallback)
    code = np.where(iv.has_final, twr.SOURCE_FINAL,
                    np.where(np.isfinite(fallback), twr.SOURCE_SUCCESSIVE, twr.SOURCE_NONE))
    ref = twr.ranges(iv, ratio, code)
    fast = twr.ranges_from_stamps(stamps, 40, missing=missing, fallback_ratio=fallback, chunk=999)
    assert np.array_equal(fast.ds_twr_m, ref.ds_twr_m, equal_nan=True)
    for name in ("ss_twr_m", "ss_twr_cfo_m", "responder_ppm"):
        a, b = getattr(fast, name), getattr(ref, name)
        assert np.array_equal(np.isnan(a), np.isnan(b)), name
        assert np.allclose(a, b, rtol=1e-12, atol=1e-12, equal_nan=True), name
    assert np.array_equal(fast.ratio_source, ref.ratio_source)
    assert set(fast.ratio_source_labels) == {"", "final", "successive"}
