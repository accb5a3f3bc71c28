"""Hardware delays (eq. 9-12) from simulated DS-TWR pairs: recovery, identifiability, typos."""

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.core.ranging import hwdelay
from app.core.ranging import twr

from tests.fixtures import synth
from app.core.ranging.bias import bias_m
from app.core.ranging.constants import SPEED_OF_LIGHT_AIR_M_S as C
from app.core.ranging.constants import TICK_S
from app.core.ranging.defaults import default_bias
from app.errors import CalibrationError, InputError

DELAYS = {"A": 0.42, "B": -0.35, "C": 0.81, "D": -0.66, "E": 0.15}


def _devices(delays, rng):
    return tuple(synth.SimDevice(k, float(rng.uniform(-5, 5)), 0.4 * x, 0.6 * x,
                                 float(rng.uniform(0, 2**40))) for k, x in delays.items())


def _pairs(delays, links, rounds=100, seed=0, bias=None, noise_m=0.03):
    """DS-TWR rows (a, b, measured, true, rssi) for links [(dev, dev, true_m), ...]."""
    rng = np.random.default_rng(seed)
    devs = _devices(delays, rng)
    ids = [d.id for d in devs]
    a, b, m, t, r = [], [], [], [], []
    for k, (x, y, dist) in enumerate(links):
        init, resp, start = synth.pair_schedule(len(devs), [(ids.index(x), ids.index(y))], rounds,
                                                period_s=0.02, start_s=1.0 + 10 * k)
        ex = synth.simulate_exchanges(devs, init, resp, np.full(rounds, dist), start, rng=rng,
                                      bias=bias, noise_m=noise_m, rsl_dbm=np.full(rounds, -88.0))
        iv = twr.exchange_intervals(ex.stamps(), 40)
        m.append(twr.tof_to_m(twr.ds_twr_tof(iv.round_a, iv.reply_b, iv.reply_a, iv.round_b)))
        a += list(ex.initiator)
        b += list(ex.responder)
        t.append(ex.distance_m)
        r.append(ex.rssi_dbm)
    return a, b, np.concatenate(m), np.concatenate(t), np.concatenate(r)


def _complete(devs, base=8.0):
    return [(x, y, base + i) for i, (x, y) in enumerate(itertools.combinations(devs, 2))]


def test_delays_recovered_within_005_ns_from_simulated_pairs():
    a, b, m, t, _ = _pairs(DELAYS, _complete(DELAYS))
    res = hwdelay.estimate_delays(a, b, m, t)
    for d in res.delays:
        assert abs(d.delay_ns - DELAYS[d.device]) < 0.05, d
        assert 0.0 < d.std_ns < 0.05 and d.identifiable and not d.reference
    assert not res.flagged
    assert res.dof == 10 - 5


def test_removing_the_bias_shape_leaves_its_shift_a4_in_the_delays():
    shape = default_bias(5, 64)
    a, b, m, t, rssi = _pairs(DELAYS, _complete(DELAYS), bias=lambda rsl: bias_m(rsl, shape))
    res = hwdelay.estimate_delays(a, b, m, t, rssi_dbm=rssi, shape=shape)
    shift_ns = shape.a4 / C * 1e9  # c (X_a + X_b) / 2 = a4 for every pair
    for d in res.delays:
        assert abs(d.delay_ns - (DELAYS[d.device] + shift_ns)) < 0.05


def test_three_devices_in_a_triangle_are_the_minimum():
    tri = {k: DELAYS[k] for k in "ABC"}
    a, b, m, t, _ = _pairs(tri, [("A", "B", 9.0), ("B", "C", 11.0), ("C", "A", 13.0)])
    res = hwdelay.estimate_delays(a, b, m, t)
    assert res.dof == 0
    assert all(abs(d.delay_ns - tri[d.device]) < 0.05 for d in res.delays)


def test_bipartite_pairs_are_refused_naming_both_sides_until_a_reference_is_given():
    x = {"A1": 0.3, "A2": -0.4, "T1": 0.7, "T2": 0.1}
    links = [("A1", "T1", 9.0), ("A1", "T2", 10.0), ("A2", "T1", 11.0), ("A2", "T2", 12.0)]
    a, b, m, t, _ = _pairs(x, links)
    with pytest.raises(CalibrationError) as exc:
        hwdelay.estimate_delays(a, b, m, t)
    text = str(exc.value)
    assert "A1, A2 | T1, T2" in text and "--reference" in text
    res = hwdelay.estimate_delays(a, b, m, t, references={"A1": 0.3})
    for d in res.delays:
        assert abs(d.delay_ns - x[d.device]) < 0.05
    assert res.delay_of("A1").reference and res.delay_of("A1").std_ns == 0.0


def test_disconnected_pairs_name_the_separate_groups_and_partial_solves_each():
    two = {**{k: DELAYS[k] for k in "ABC"}, "P": 0.2, "Q": -0.1, "R": 0.5}
    links = [("A", "B", 9.0), ("B", "C", 10.0), ("C", "A", 11.0),
             ("P", "Q", 9.5), ("Q", "R", 10.5), ("R", "P", 11.5)]
    a, b, m, t, _ = _pairs(two, links)
    with pytest.raises(InputError, match=r"2 separate groups of devices: \{A, B, C\}; \{P, Q, R\}"):
        hwdelay.estimate_delays(a, b, m, t)
    res = hwdelay.estimate_delays(a, b, m, t, partial=True)
    assert any("separate groups" in w for w in res.warnings)
    assert all(abs(d.delay_ns - two[d.device]) < 0.05 for d in res.delays)


def test_partial_leaves_unidentifiable_devices_empty():
    x = {**{k: DELAYS[k] for k in "ABC"}, "P": 0.2, "Q": -0.1}
    links = [("A", "B", 9.0), ("B", "C", 10.0), ("C", "A", 11.0), ("P", "Q", 9.5)]
    a, b, m, t, _ = _pairs(x, links, rounds=20)
    res = hwdelay.estimate_delays(a, b, m, t, partial=True)
    assert np.isnan(res.delay_of("P").delay_ns) and not res.delay_of("P").identifiable
    assert abs(res.delay_of("A").delay_ns - x["A"]) < 0.06


def test_fewer_than_three_devices_need_a_reference():
    x = {"A": 0.3, "B": -0.2}
    a, b, m, t, _ = _pairs(x, [("A", "B", 10.0)])
    with pytest.raises(InputError, match=r"only 2 devices \(A, B\)"):
        hwdelay.estimate_delays(a, b, m, t)
    res = hwdelay.estimate_delays(a, b, m, t, references={"A": 0.3})
    assert abs(res.delay_of("B").delay_ns - (-0.2)) < 0.05
    with pytest.raises(InputError, match="reference device Z is in no pair"):
        hwdelay.estimate_delays(a, b, m, t, references={"Z": 0.0})


def _mistype(t, a, b, pair, wrong):
    t = t.copy()
    sel = np.array([{x, y} == set(pair) for x, y in zip(a, b)])
    t[sel] = wrong
    return t


def test_a_distance_typed_5_2_instead_of_2_5_is_named_and_left_out():
    links = _complete(DELAYS)
    links[0] = ("A", "B", 2.5)
    a, b, m, t, _ = _pairs(DELAYS, links, seed=3)
    t_bad = _mistype(t, a, b, ("A", "B"), 5.2)
    res = hwdelay.estimate_delays(a, b, m, t_bad)
    assert [(p.a, p.b, p.true_m) for p in res.flagged] == [("A", "B", 5.2)]
    assert res.flagged[0].expected_true_m == pytest.approx(2.5, abs=0.02)
    expected = f"probably {res.flagged[0].expected_true_m:.3f} m"
    assert any("A-B at 5.200 m" in w and expected in w for w in res.warnings)
    for d in res.delays:  # the rest of the pairs still give every delay
        assert abs(d.delay_ns - DELAYS[d.device]) < 0.06


def test_a_near_miss_of_10_cm_is_flagged_too():
    a, b, m, t, _ = _pairs(DELAYS, _complete(DELAYS), seed=4)
    t_bad = _mistype(t, a, b, ("C", "E"), float(t[[{x, y} == {"C", "E"} for x, y in zip(a, b)]][0]) + 0.10)
    res = hwdelay.estimate_delays(a, b, m, t_bad)
    assert [(p.a, p.b) for p in res.flagged] == [("C", "E")]
    assert res.flagged[0].residual_m == pytest.approx(-0.10, abs=0.02)


def test_clean_pairs_raise_no_false_flags():
    six = {**DELAYS, "F": 0.33}
    for seed in range(8):
        a, b, m, t, _ = _pairs(six, _complete(six), rounds=30, seed=100 + seed)
        assert not hwdelay.estimate_delays(a, b, m, t).flagged, seed


def test_antenna_delay_register_value_cancels_the_delay_in_ds_twr():
    """Convention check against the DW1000's behaviour: TX_ANTD is added to TX stamps and
    RX_ANTD subtracted from RX stamps; the computed register value removes X."""
    x = {"A": 1.0, "B": 0.0}
    rng = np.random.default_rng(9)
    devs = _devices(x, rng)
    ex = synth.simulate_exchanges(devs, np.zeros(200, int), np.ones(200, int), np.full(200, 10.0),
                                  np.linspace(1, 10, 200), rng=rng)
    base = 16436
    delta = int(hwdelay.antenna_delay_ticks(1.0, base, "both")) - base
    assert delta == round(1e-9 / TICK_S / 2)
    s = ex.stamps()
    # A is the initiator: its TX stamps (poll_tx, final_tx) later, its RX stamp earlier
    s = {**s, "poll_tx": s["poll_tx"] + delta, "final_tx": s["final_tx"] + delta,
         "resp_rx": s["resp_rx"] - delta}
    iv = twr.exchange_intervals(s, 40)
    ds = twr.tof_to_m(twr.ds_twr_tof(iv.round_a, iv.reply_b, iv.reply_a, iv.round_b))
    assert abs(np.mean(ds) - 10.0) < 0.003  # 1 ns would be 15 cm uncorrected
    assert hwdelay.antenna_delay_ticks(1.0, base, "total") == base + round(1e-9 / TICK_S)
    assert np.isnan(hwdelay.antenna_delay_ticks(np.nan))


@st.composite
def _graphs(draw):
    n = draw(st.integers(3, 8))
    devs = [f"D{i}" for i in range(n)]
    edges = {(0, 1), (1, 2), (0, 2)}  # an odd cycle
    for i in range(3, n):  # connect every further device
        edges.add((draw(st.integers(0, i - 1)), i))
    extra = draw(st.lists(st.tuples(st.integers(0, n - 1), st.integers(0, n - 1)), max_size=10))
    edges |= {(min(p, q), max(p, q)) for p, q in extra if p != q}
    delays = draw(st.lists(st.floats(-3.0, 3.0), min_size=n, max_size=n))
    return devs, sorted(edges), delays


@settings(max_examples=80, deadline=None)
@given(g=_graphs(), dist=st.floats(1.0, 50.0))
def test_noise_free_pairs_on_any_graph_with_an_odd_cycle_give_the_exact_delays(g, dist):
    devs, edges, delays = g
    a = [devs[p] for p, _ in edges]
    b = [devs[q] for _, q in edges]
    true = np.full(len(edges), dist)
    meas = true + C * 0.5 * (np.array([delays[p] for p, _ in edges])
                             + np.array([delays[q] for _, q in edges])) * 1e-9
    res = hwdelay.estimate_delays(a, b, meas, true)
    got = np.array([res.delay_of(d).delay_ns for d in devs])
    assert np.allclose(got, delays, atol=1e-6)
    assert not res.flagged
