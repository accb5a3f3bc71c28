"""Pair plans that determine every delay, the suggested distance, clock offsets by least squares."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from app.core.ranging.constants import SPEED_OF_LIGHT_AIR_M_S
from app.core.ranging.hwdelay import estimate_delays
from app.core.ranging.power import LINEAR_REGIME_MAX_DBM
from app.errors import CalibrationError
from app.workflow import devicecal as dc
from app.workflow.collect import Exchanges

C_NS = SPEED_OF_LIGHT_AIR_M_S * 1e-9


@pytest.mark.parametrize("prf", [16, 64])
def test_suggested_distance_is_in_the_linear_regime(prf):
    d = dc.suggested_pair_distance_m(prf)
    level = dc.LEVEL_AT_1M_DBM - 20 * math.log10(d)  # the free-space budget it assumes
    assert level < LINEAR_REGIME_MAX_DBM[prf] - 1.5
    assert d < 40  # and not absurdly far
    assert dc.suggested_pair_distance_m(prf, tx_power_db=9.0) < d  # less power: closer


def _delays_from(pairs, truth, references=None):
    a = [p[0] for p in pairs for _ in range(3)]
    b = [p[1] for p in pairs for _ in range(3)]
    true = np.full(len(a), 25.0)
    rng = np.random.default_rng(3)
    meas = true + C_NS * 0.5 * (np.array([truth[x] for x in a]) + np.array([truth[x] for x in b]))
    meas += rng.normal(0, 0.002, len(a))
    return estimate_delays(a, b, meas, true, references=references)


@pytest.mark.parametrize("n", [3, 4, 9])
def test_plan_determines_every_delay(n):
    devs = [f"A{k}" for k in range(1, n + 1)]
    truth = {d: 0.1 * k - 0.3 for k, d in enumerate(devs)}
    pairs = dc.plan_pairs(devs)
    assert len(pairs) == 3 + 2 * (n - 3)
    res = _delays_from(pairs, truth)
    for d in devs:
        assert res.delay_of(d).delay_ns == pytest.approx(truth[d], abs=0.03)


def test_known_devices_are_references_and_are_not_paired_again():
    devs = ["A1", "A2", "A3", "A4", "A5"]
    truth = {"A1": 0.4, "A2": -0.3, "A3": 0.8, "A4": -0.6, "A5": 0.1}
    pairs = dc.plan_pairs(devs, known=["A1", "A2"])
    assert all(p[0] in ("A1", "A2") and p[1] in ("A3", "A4", "A5") for p in pairs)
    res = _delays_from(pairs, truth, references={"A1": 0.4, "A2": -0.3})
    for d in ("A3", "A4", "A5"):
        assert res.delay_of(d).delay_ns == pytest.approx(truth[d], abs=0.03)
    assert dc.plan_pairs(devs, known=devs) == []


def test_blocked_links_are_not_paired():
    devs = ["A1", "A2", "A3", "A4", "A5"]
    avoid = {frozenset(("A1", "A3")), frozenset(("A2", "A4"))}
    pairs = dc.plan_pairs(devs, avoid=avoid)
    assert not {frozenset(p) for p in pairs} & avoid
    tri = {d for p in pairs[:3] for d in p}
    assert len(tri) == 3 and all(frozenset(p) not in avoid for p in itertools.combinations(tri, 2))
    truth = {d: 0.2 * k for k, d in enumerate(devs)}
    res = _delays_from(pairs, truth)
    assert all(res.delay_of(d).delay_ns == pytest.approx(truth[d], abs=0.03) for d in devs)
    # four devices whose every triangle has a blocked link: no plan can determine the delays
    with pytest.raises(CalibrationError, match="no three devices"):
        dc.plan_pairs(devs[:4], avoid=avoid)


def test_two_devices_alone_cannot_be_calibrated():
    with pytest.raises(CalibrationError, match="at least three devices"):
        dc.plan_pairs(["A1", "A2"])


def _exchanges(pairs, ppm, n=40, seed=1):
    ids = sorted({d for p in pairs for d in p})
    rng = np.random.default_rng(seed)
    a, b, val = [], [], []
    for x, y in pairs:
        for _ in range(n):
            a.append(ids.index(x))
            b.append(ids.index(y))
            val.append(ppm[y] - ppm[x] + rng.normal(0, 0.15))
    m = len(a)
    return Exchanges(ids=tuple(ids), stops=(), a=np.array(a), b=np.array(b),
                     time_s=np.arange(m) * 0.01, range_m=np.full(m, 20.0), rssi_dbm=np.full(m, -85.0),
                     ppm=np.array(val), stop=np.full(m, -1), ds=np.ones(m, dtype=bool))


def test_clock_offsets_against_the_reference_device():
    ppm = {"A1": 2.1, "A2": -3.4, "A3": 4.2, "T1": -1.0}
    pairs = [("A1", "A2"), ("A2", "A1"), ("A2", "A3"), ("A3", "T1"), ("T1", "A1")]
    out = dc.clock_offsets(_exchanges(pairs, ppm), "A1")
    assert set(out) == {"A2", "A3", "T1"}
    for d, est in out.items():
        assert est.clock_ppm == pytest.approx(ppm[d] - ppm["A1"], abs=4 * est.std_ppm + 0.01)
        assert 0 < est.std_ppm < 0.1


def test_pair_recording_leaves_out_exchanges_far_from_the_laser_distance():
    ex = _exchanges([("A1", "A2")], {"A1": 0.0, "A2": 0.0}, n=10)
    r = ex.range_m.copy()
    r[:4] = 19.3  # recorded before the devices were 26 m apart
    r[4:] = 26.05
    ex = Exchanges(ex.ids, ex.stops, ex.a, ex.b, ex.time_s, r, ex.rssi_dbm, ex.ppm, ex.stop, ex.ds)
    rec = dc.pair_recording(ex, "A1", "A2", 26.0, since=0.0)
    assert rec.n == 6 and np.all(rec.measured_m == 26.05)
    assert dc.pair_count(ex, "A1", "A2", 0.0, 26.0) == 6
    assert dc.pair_count(ex, "A1", "A2", 0.0) == 10
