"""The step controllers without devices: a fake station, recorded exchanges, the rules.

Truth: the collector's own arrays (counts), the paper's DS-TWR ranges of a simulated pair, and
the flow's rules. The end-to-end runs over the serial stack are in tests/test_commission.py
and tests/workflow/test_resume.py.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.core.site.flow import DeviceStatus, Flow, PageId, Session
from app.store import CalibrationStore
from app.workflow import ranges as rg
from app.workflow.collect import Collector, Exchanges
from app.workflow.steps import (DeviceCalStep, RunProgress, StepContext, StepOptions,
                                TopologyStep, known_delays)
from app.workflow.steps.counts import LinkCounter
from app.workflow.steps.resume import exchanges_slice

CFG = "ch5-prf64-p128-6800kbps"


def _ex(rng, n, ids=("A1", "A2", "A3", "A4", "T1"), stops=("T1@1", "T1@2")) -> Exchanges:
    a = rng.integers(0, len(ids), n).astype(np.int32)
    b = (a + rng.integers(1, len(ids), n)) % len(ids)
    tag = ids.index("T1")
    with_tag = (a == tag) | (b == tag)
    stop = np.where(with_tag & (rng.random(n) < 0.8), rng.integers(0, len(stops), n), -1)
    return Exchanges(ids=ids, stops=stops, a=a, b=b.astype(np.int32), time_s=np.arange(n) * 0.01,
                     range_m=rng.uniform(1, 20, n), rssi_dbm=np.full(n, -85.0),
                     ppm=np.zeros(n), stop=stop.astype(np.int32), ds=np.ones(n, dtype=bool))


def test_link_counter_grows_with_the_data_and_agrees_with_a_full_count():
    rng = np.random.default_rng(3)
    ex = _ex(rng, 3000)
    counter = LinkCounter()
    anchors = ["A1", "A2", "A3", "A4"]
    seen = 0
    for end in (10, 700, 701, 3000):  # a growing snapshot, as the pages see it
        part = exchanges_slice(ex, 0, end)
        assert counter.update(part) == end - seen  # only the new rows
        seen = end
        assert counter.n == end
        assert counter.stop_statuses(anchors) == rg.stop_statuses(part, anchors, ["T1"])
        for k in (1, 10, 50):
            assert counter.anchor_links(anchors, k) == rg.anchor_links(part, anchors, k)
    # only the new rows are counted: a second update with the same snapshot adds nothing
    assert counter.update(ex) == 0
    # a new phase (fewer rows) starts again
    assert counter.update(exchanges_slice(ex, 0, 5)) == 5


def test_collector_takes_back_stored_exchanges_with_their_stops():
    rng = np.random.default_rng(4)
    ex = _ex(rng, 500)
    c = Collector(["A1", "A2", "A3", "A4", "T1"], ["T1"])
    c.add_exchanges(exchanges_slice(ex, 0, 200))
    c.add_exchanges(exchanges_slice(ex, 200))
    got = c.snapshot()
    assert got.ids == ex.ids and got.stops == ex.stops
    for k in ("a", "b", "stop", "range_m", "time_s"):
        assert np.array_equal(getattr(got, k), getattr(ex, k)), k
    assert rg.stop_statuses(got, ["A1", "A2"], ["T1"]) == rg.stop_statuses(ex, ["A1", "A2"], ["T1"])


class FakeStation:
    """A station whose collector the test fills; remembers what was asked of it."""

    def __init__(self, ids, tags):
        self.collector = Collector(ids, tags, settle_s=0.0)
        self.ranging = []

    def set_ranging(self, active):
        self.ranging.append(None if active is None else frozenset(active))

    def new_phase(self):
        self.collector = Collector(self.collector.usb, self.collector.tags, settle_s=0.0)
        return self.collector

    def write_calibration(self, device_id, record):
        raise AssertionError("not asked")


def _devices():
    return tuple(DeviceStatus(id=i, role="tag" if i == "T1" else "anchor", eui64=f"DECA{k:012X}",
                              uwb_config=CFG, port=f"/dev/ttyACM{k}")
                 for k, i in enumerate(("A1", "A2", "A3", "A4", "T1")))


def _ctx(tmp_path, **opts):
    store = CalibrationStore(tmp_path / "db.sqlite")
    session = Session(site="bench", devices=_devices())
    # the tag is heard over the air: its exchanges come from the anchors' own reports
    st = FakeStation([d.id for d in session.devices if d.id != "T1"], ["T1"])
    prog = RunProgress.open(store, "test", "bench")
    return StepContext(session=session, flow=Flow(), store=store, station=st, progress=prog,
                       options=StepOptions(**opts)), store


def _stop_rows(anchors, tag, n_each, t):
    return [{"side": "initiator", "initiator": a, "responder": tag, "range_m": 5.0,
             "time_s": t + 0.001 * k, "rssi_dbm": -80.0, "reported_ppm": 0.0}
            for k in range(n_each) for a in anchors]


def test_a_tag_stop_ends_by_the_one_rule(tmp_path):
    """Not before the dwell, and not before four anchors have min_ranges ranges each."""
    ctx, store = _ctx(tmp_path, stop_dwell_s=2.0, min_ranges_per_link=10, timeout_s=30.0)
    step = TopologyStep(ctx, stops=[0, 1])
    step.start(100.0)
    assert step.request.action == "tag_to_stop" and step.request.args == ("T1", 0)
    step.hands_done(100.0)
    col = ctx.station.collector
    col.add(_stop_rows(["A1", "A2", "A3", "A4"], "T1", 12, 100.5))
    step.poll(101.0, col.snapshot())  # enough ranges, but the dwell is not over
    assert step.current is not None
    step.poll(102.5, col.snapshot())
    assert step.current is None and step.recorded == ["T1@1"]
    # the second stop: three anchors only, so it waits until dwell + timeout
    step.hands_done(103.0)
    col.add(_stop_rows(["A1", "A2", "A3"], "T1", 30, 103.5))
    step.poll(110.0, col.snapshot())
    assert step.current is not None
    step.poll(135.5, col.snapshot())
    assert step.current is None and step.recorded == ["T1@1", "T1@2"]
    assert any("only 3 anchors" in m.text for m in step.take_messages())
    # both stops are in the database for a resumed run
    assert [name for name, _, _ in ctx.progress.stops()] == ["T1@1", "T1@2"]
    store.close()


def test_resumed_topology_records_only_the_missing_stops(tmp_path):
    ctx, store = _ctx(tmp_path, stop_dwell_s=0.5)
    step = TopologyStep(ctx, stops=[0, 1, 2])
    step.start(0.0)
    step.hands_done(0.0)
    ctx.station.collector.add(_stop_rows(["A1", "A2", "A3", "A4"], "T1", 12, 0.1))
    step.poll(1.0, ctx.station.collector.snapshot())
    assert step.recorded == ["T1@1"]
    again = StepContext(session=Session(site="bench", devices=_devices()), flow=Flow(),
                        store=store, station=FakeStation(["A1"], ["T1"]),
                        progress=RunProgress.open(store, "test", "bench"))
    assert again.progress.resumed
    step2 = TopologyStep(again, stops=[0, 1, 2])
    step2.start(50.0)
    assert step2.recorded == ["T1@1"] and step2.request.args == ("T1", 1)
    snap = again.station.collector.snapshot()
    assert rg.stop_statuses(snap, ["A1", "A2", "A3", "A4"], ["T1"])["T1@1"].anchors_with(10) == 4
    store.close()


def test_a_stored_zero_delay_std_stays_zero(tmp_path):
    ctx, store = _ctx(tmp_path)
    a1 = ctx.session.devices[0]
    store.upsert_device(a1.eui64, short_id="A1", role="anchor",
                        uwb_config={"channel": 5, "prf_mhz": 64, "preamble": 128,
                                    "data_rate_kbps": 6800})
    store.record_hw_delay(a1.eui64, CFG, 0.25, 0.0, method="test")
    ctx.session.devices = tuple(DeviceStatus(**{**d.__dict__, "known_delay": d.id == "A1"})
                                for d in ctx.session.devices)
    assert known_delays(ctx) == {"A1": (0.25, 0.0)}
    store.close()


def test_a_laser_reading_ten_times_off_is_questioned(tmp_path):
    ctx, store = _ctx(tmp_path)
    step = DeviceCalStep(ctx)
    step.start(0.0)
    assert step.request.action == "place_pair"
    a, b, distance = step.request.args
    step.hands_done(1.0, distance * 10)
    msgs = step.take_messages()
    assert any(m.level == "question" and "times the suggested" in m.text for m in msgs)
    assert step.request is not None and step.recording is None  # still waiting
    step.hands_done(1.0, distance * 10, confirmed=True)
    assert step.recording is not None and ctx.station.ranging[-1] == frozenset((a, b))
    store.close()


def _pair_exchanges(a, b, distance, t0, n) -> Exchanges:
    """n complete DS-TWR exchanges between a and b at ``distance`` from host time t0."""
    return Exchanges(ids=(a, b), stops=(), a=np.zeros(n, dtype=np.int32),
                     b=np.ones(n, dtype=np.int32), time_s=t0 + 0.01 * np.arange(n),
                     range_m=np.full(n, distance + 0.05), rssi_dbm=np.full(n, -88.0),
                     ppm=np.zeros(n), stop=np.full(n, -1, dtype=np.int32),
                     ds=np.ones(n, dtype=bool))


def test_calibration_progress_covers_every_pair_and_each_pair_is_stored(tmp_path):
    ctx, store = _ctx(tmp_path, pair_exchanges=5)
    step = DeviceCalStep(ctx)
    step.start(0.0)
    n = len(step.pairs)
    assert n == 3 + 2 * 2  # a triangle, then two partners for each further device
    fractions, mounted = [], []
    for k in range(n):
        a, b, distance = step.request.args
        t = 10.0 * k
        step.hands_done(t, distance)
        assert ctx.station.ranging[-1] == frozenset((a, b))
        col = ctx.station.collector
        col.add_exchanges(_pair_exchanges(a, b, distance, t + 1.0, 3))
        step.poll(t + 2.0, col.snapshot())
        fractions.append(step.progress[0])
        col.add_exchanges(_pair_exchanges(a, b, distance, t + 3.0, 3))
        step.poll(t + 4.0, col.snapshot())
        fractions.append(step.progress[0])
        mounted += [c.args[0] for c in step.take_chores()]
    assert fractions == sorted(fractions)
    assert fractions[0] == pytest.approx(3 / 5 / n) and fractions[-1] == pytest.approx(1.0)
    assert [(p.a, p.b) for p in step.recorded] == step.pairs
    assert mounted == [b for _, b in step.pairs]  # each second device mounted back
    assert step.task is not None and step.task.name == "fit hardware delays"
    assert ctx.station.ranging[-1] is None  # everything ranges again
    stored = ctx.progress.pairs()
    assert [(p.a, p.b, p.n) for p in stored] == [(a, b, 6) for a, b in step.pairs]
    store.close()
