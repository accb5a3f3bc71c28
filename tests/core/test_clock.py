"""Clock factor and offset (eq. 5, 6), absolute calibration, ratios from successive exchanges."""

import numpy as np
import pytest

from app.core.ranging import clock
from app.core.ranging import twr

from tests.fixtures import synth
from app.core.ranging.constants import WRAP_40
from app.core.ranging.timestamps import low_bits
from app.errors import InputError


def _truth_ratio(ppm_a, ppm_b):
    return (1 + ppm_b * 1e-6) / (1 + ppm_a * 1e-6)


def _sequence(ppm_a, ppm_b, n=300, seed=1, period_s=0.1, noise_m=0.03):
    rng = np.random.default_rng(seed)
    devs = (synth.SimDevice("A", ppm_a, phase_ticks=rng.uniform(0, WRAP_40)),
            synth.SimDevice("B", ppm_b, phase_ticks=rng.uniform(0, WRAP_40)))
    init, resp, start = synth.pair_schedule(2, [(0, 1)], n, period_s=period_s, alternate=False)
    return synth.simulate_exchanges(devs, init, resp, np.full(n, 7.0), start, rng=rng,
                                    noise_m=noise_m)


def test_eq5_and_eq6_give_a_device_offset_against_a_perfect_clock():
    ex = _sequence(3.7, 0.0, n=400)  # B is fed by the reference clock
    iv = twr.exchange_intervals(ex.stamps(), 40)
    f_ab = clock.clock_factor(iv.round_a, iv.reply_a, iv.round_b, iv.reply_b)
    eps = clock.clock_offset_ppm(f_ab)
    # one exchange: 3 cm of range noise over a ~1.3 ms window is ~0.15 ppm
    assert 0.05 < np.std(eps) < 0.3
    assert np.mean(eps) == pytest.approx(3.7, abs=4 * np.std(eps) / np.sqrt(len(eps)))


def test_absolute_calibration_returns_every_device_offset_with_its_deviation():
    rng = np.random.default_rng(7)
    truth = {"REF": 0.0, "D1": 4.2, "D2": -2.9, "D3": 0.6}
    devs = tuple(synth.SimDevice(k, v, phase_ticks=rng.uniform(0, WRAP_40)) for k, v in truth.items())
    pairs = [(0, 1), (0, 2), (3, 0)]  # the reference as responder and as initiator
    init, resp, start = synth.pair_schedule(4, pairs, 400, period_s=0.05)
    ex = synth.simulate_exchanges(devs, init, resp, np.full(len(init), 5.0), start, rng=rng,
                                  noise_m=0.03)
    iv = twr.exchange_intervals(ex.stamps(), 40)
    got = {c.device: c for c in clock.absolute_clock_offsets(ex.initiator, ex.responder, iv, "REF")}
    assert set(got) == {"D1", "D2", "D3"}
    for dev, c in got.items():
        assert c.n >= 395  # all 400 but a few beyond 5 robust sigmas
        assert 0 < c.std_ppm < 0.012
        assert abs(c.clock_ppm - truth[dev]) < 4 * c.std_ppm + 1e-3
    with pytest.raises(InputError, match="reference device 'XX'"):
        clock.absolute_clock_offsets(ex.initiator, ex.responder, iv, "XX")


def test_successive_exchanges_give_the_ratio_far_more_precisely_than_one_exchange():
    ex = _sequence(-2.5, 1.5)
    iv = twr.exchange_intervals(ex.stamps(), 40)
    truth = _truth_ratio(-2.5, 1.5)
    per_exchange = clock.final_ratio(iv)
    succ = clock.successive_ratio(ex.stamps(), 40, time_s=ex.time_s)
    err_final = np.std((per_exchange - truth) * 1e6)
    err_succ = np.max(np.abs((succ - truth) * 1e6))
    assert err_final > 0.01  # timing noise over a ~1.3 ms window
    assert err_succ < 0.002  # the same noise over 100 ms
    assert err_succ < err_final / 10


def test_successive_ratio_on_signed_32_bit_logs_counts_wraps_with_host_time():
    ex = _sequence(4.0, -1.0, period_s=0.166)  # 2.5 wraps of the 32-bit counter per interval
    stamps = {k: low_bits(v, 32, signed=True) for k, v in ex.stamps().items()}
    jitter = np.random.default_rng(5).uniform(-0.015, 0.015, len(ex))
    succ = clock.successive_ratio(stamps, 32, time_s=ex.time_s + jitter)
    assert np.max(np.abs((succ - _truth_ratio(4.0, -1.0)) * 1e6)) < 0.002
    # without host times the wraps cannot be counted
    assert np.isnan(clock.successive_ratio(stamps, 32)).all()


def test_successive_ratio_survives_lost_and_mismatched_exchanges():
    ex = _sequence(1.0, -3.0, n=200)
    keep = np.ones(len(ex), bool)
    keep[[20, 21, 22, 90]] = False  # lost exchanges: longer intervals
    stamps = {k: v[keep].copy() for k, v in ex.stamps().items()}
    stamps["poll_rx"][50] += 40_000  # one corrupted stamp (0.6 us)
    succ = clock.successive_ratio(stamps, 40, time_s=ex.time_s[keep])
    err = np.abs((succ - _truth_ratio(1.0, -3.0)) * 1e6)
    assert np.isfinite(succ).all()
    assert np.max(err) < 0.005


def test_interleaved_pairs_each_get_their_own_ratio():
    rng = np.random.default_rng(11)
    devs = (synth.SimDevice("A", 2.0, phase_ticks=1e9), synth.SimDevice("B", -3.0, phase_ticks=5e11),
            synth.SimDevice("C", 5.0, phase_ticks=9e11))
    init, resp, start = synth.pair_schedule(3, [(0, 1), (0, 2), (2, 1)], 80, period_s=0.1,
                                            alternate=False)
    ex = synth.simulate_exchanges(devs, init, resp, np.full(len(init), 4.0), start, rng=rng)
    pair = np.array([f"{a}>{b}" for a, b in zip(ex.initiator, ex.responder)], dtype=object)
    succ = clock.successive_ratio(ex.stamps(), 40, pair=pair, time_s=ex.time_s)
    truth = _truth_ratio(ex.ppm_a, ex.ppm_b)
    assert np.max(np.abs((succ - truth) * 1e6)) < 0.005


def test_ratio_modes_and_sources():
    ex = _sequence(2.0, -2.0, n=20)
    missing = {"final_tx": np.arange(20) >= 10, "final_rx": np.zeros(20, bool)}
    iv = twr.exchange_intervals(ex.stamps(), 40, missing)
    ratio, source = clock.clock_ratios(iv, ex.stamps(), 40, "auto", missing=missing, time_s=ex.time_s)
    labels = [twr.RATIO_SOURCES[c] for c in source]
    assert labels == ["final"] * 10 + ["successive"] * 10
    assert np.isfinite(ratio).all()
    r_none, s_none = clock.clock_ratios(iv, ex.stamps(), 40, "none")
    assert np.isnan(r_none).all() and set(s_none.tolist()) == {twr.SOURCE_NONE}
    r_fin, _ = clock.clock_ratios(iv, ex.stamps(), 40, "final")
    assert np.isnan(r_fin[10:]).all()
    with pytest.raises(InputError, match="clock ratio mode"):
        clock.clock_ratios(iv, ex.stamps(), 40, "magic")
