"""Ranges for the solver: eq. 8 and eq. 11 corrections, stops as devices, pair means."""

from __future__ import annotations

import numpy as np
import pytest

from app.core.ranging.bias import shape_m
from app.core.ranging.constants import SPEED_OF_LIGHT_AIR_M_S
from app.core.ranging.defaults import default_bias
from app.core.site.flow import DeviceCal
from app.workflow import ranges as rg
from app.workflow.collect import Exchanges

SHAPE = default_bias(5, 64)


def _ex(rows, stops=()):
    """rows: (a, b, true_m, rssi, stop index)."""
    ids = sorted({r[0] for r in rows} | {r[1] for r in rows})
    m = len(rows)
    return Exchanges(ids=tuple(ids), stops=tuple(stops),
                     a=np.array([ids.index(r[0]) for r in rows]), b=np.array([ids.index(r[1]) for r in rows]),
                     time_s=np.arange(m, dtype=float), range_m=np.array([r[2] for r in rows], dtype=float),
                     rssi_dbm=np.array([r[3] for r in rows], dtype=float), ppm=np.zeros(m),
                     stop=np.array([r[4] for r in rows]), ds=np.ones(m, dtype=bool))


def test_corrections_remove_the_bias_shape_and_the_delays():
    cals = {"A1": DeviceCal("A1", 0.4, 0.02, "measured"), "A2": DeviceCal("A2", -0.7, 0.02, "measured")}
    true, rssi = np.array([5.0, 18.0]), np.array([-72.0, -88.0])
    measured = true + shape_m(rssi, SHAPE) + SPEED_OF_LIGHT_AIR_M_S * 0.5 * (0.4 - 0.7) * 1e-9
    ex = _ex([("A1", "A2", measured[0], rssi[0], -1), ("A2", "A1", measured[1], rssi[1], -1)])
    np.testing.assert_allclose(rg.corrected_ranges(ex, cals, SHAPE), true, atol=1e-12)


def test_tag_ranges_become_ranges_to_their_stop_and_the_rest_is_left_out():
    ex = _ex([("A1", "A2", 10.0, -80, -1), ("A1", "T1", 5.0, -75, 0), ("T1", "A2", 6.0, -75, 1),
              ("A2", "T1", 7.0, -75, -1)], stops=("T1@1", "T1@2"))
    rows, f, t = rg.selection(ex, ["A1", "A2"], ["T1"])
    assert list(zip(f, t)) == [("A1", "A2"), ("A1", "T1@1"), ("T1@2", "A2")]
    data = rg.topology_ranges(ex, {}, None, ["A1", "A2"], ["T1"])
    assert data.n_rows == 3 and set(data.device_ids) == {"A1", "A2", "T1@1", "T1@2"}
    assert data.is_tag.tolist() == [d.startswith("T1@") for d in data.device_ids]
    assert rg.physical_id("T1@2") == "T1" and rg.physical_id("A1") == "A1"


def test_stop_statuses_count_ranges_per_anchor():
    rows = [("A1", "T1", 5.0, -75, 0)] * 12 + [("T1", "A2", 5.0, -75, 0)] * 3 + [("A1", "A2", 9.0, -80, -1)]
    st = rg.stop_statuses(_ex(rows, stops=("T1@1",)), ["A1", "A2"], ["T1"])["T1@1"]
    assert dict(st.ranges_per_anchor) == {"A1": 12, "A2": 3}
    assert st.anchors_with(10) == 1


def test_pair_means_keep_what_averaging_cannot_remove():
    rng = np.random.default_rng(5)
    r1 = 10.0 + rng.normal(0, 0.03, 400)
    r2 = 7.0 + rng.normal(0, 0.03, 25)
    ex = _ex([("A1", "A2", v, -80, -1) for v in r1] + [("A2", "A3", v, -80, -1) for v in r2])
    data = rg.topology_ranges(ex, {}, None, ["A1", "A2", "A3"], [])
    cals = {d: DeviceCal(d, 0.0, 0.04, "measured") for d in ("A1", "A2", "A3")}
    pairs, sigma = rg.pair_means(data, cals)
    assert sigma == pytest.approx(0.03, rel=0.1)
    b = rg.link_sigma_m("A1", "A2", cals)
    expected_b = np.sqrt(rg.LINK_FLOOR_M ** 2 + rg.DELAY_SHARE * 2 * (SPEED_OF_LIGHT_AIR_M_S * 0.5 * 0.04e-9) ** 2)
    assert b == pytest.approx(expected_b)
    by = {(pairs.device_ids[i], pairs.device_ids[j]): (r, s)
          for i, j, r, s in zip(pairs.from_index, pairs.to_index, pairs.range_m, pairs.std_m)}
    r, s = by[("A1", "A2")]
    assert r == pytest.approx(r1.mean()) and s == pytest.approx(np.hypot(r1.std(ddof=1) / 20, b), rel=1e-6)
    assert by[("A2", "A3")][1] > s  # fewer ranges: less certain


def test_ranges_recorded_while_moving_are_dropped():
    rows = [("A1", "T1", 5.0 + 0.01 * k, -75, 0) for k in range(20)] + [("A1", "T1", 8.0, -75, 0)] * 2
    data = rg.topology_ranges(_ex(rows, stops=("T1@1",)), {}, None, ["A1"], ["T1"])
    kept, n = rg.drop_moving_rows(data)
    assert n == 2 and kept.n_rows == 20 and kept.range_m.max() < 5.3
