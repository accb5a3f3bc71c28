"""Tag stops over the gateway: reports buffered across an unplug land where they were measured.

The simulated site runs in its own process; the station records the gateway through the real
serial stack. Expected ranges come from the site (positions, hardware delays) and the bias
shape the simulator reports as truth (eq. 8).
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from app.link import protocol as P
from app.link.devtime import DeviceClock
from app.resources import RESOURCES
from app.workflow.collect import Collector
from app.workflow.gateway import OutageLog
from app.workflow.simsite import SimulatedSite
from app.workflow.station import Station

SPEED = 2.0
STOP_S = 12.0  # device seconds at the stop
UNPLUG_AT_S, UNPLUG_S = 1.5, 10.0
C = 299_702_547.0


def _wait(st: Station, sim_seconds: float) -> None:
    st.wait(sim_seconds / SPEED)


def _stop_ranges(ex, stop: str, truth: dict) -> dict[str, np.ndarray]:
    """Per anchor: ranges at the stop minus (distance + c (X_a + X_T) / 2 + bias) [m]."""
    k = ex.stops.index(stop)
    dev = {d["id"]: d for d in truth["devices"]}
    b = truth["bias"]
    sel = ex.stop == k
    out = {}
    for a in (d for d in dev if d.startswith("A")):
        if a not in ex.ids:
            continue
        rows = sel & ex.between(a, "T1") & np.isfinite(ex.range_m)
        if rows.sum() < 10:
            continue
        pos = truth["tag_path"][int(stop.split("@")[1]) - 1]
        d = math.dist(dev[a]["position"], pos)
        hw = C * 0.5 * (dev[a]["hw_delay_ns"] + dev["T1"]["hw_delay_ns"]) * 1e-9
        q = ex.rssi_dbm[rows]
        out[a] = ex.range_m[rows] - (d + hw + b["a1"] * np.tanh(b["a2"] * (q + b["a3"])) + b["a4"])
    return out


def _scatter(per: dict[str, np.ndarray]) -> float:
    dev = np.concatenate([v - np.median(v) for v in per.values()])
    return float(np.sqrt(np.mean(dev ** 2)))


@pytest.fixture(scope="module")
def recorded():
    with SimulatedSite(RESOURCES / "sites" / "gateway.json", speed=SPEED) as sim:
        truth = sim.truth()
        outages = OutageLog()
        calm = Collector(["GW"], ["T1"])
        st = Station({"GW": sim.ports["GW"]}, None, calm, device_rate=SPEED,
                     on_link=lambda dev, up: outages.on_link(dev, up))
        outages.station = st
        st.start()
        try:
            st.client("GW").set_monitor(P.Monitor.FINALS)
            _wait(st, 3.0)  # neighbours, clock factors and the gateway's heartbeats
            sim.tag_to_stop("T1", 3)
            calm.begin_stop("T1@4", time.monotonic())
            _wait(st, STOP_S)
            calm.end_stop(time.monotonic())
            # the same stop again, the gateway's cable pulled for 10 s in the middle of it
            pulled = Collector(["GW"], ["T1"])
            st.set_collector(pulled)
            sim.tag_to_stop("T1", 3)
            pulled.begin_stop("T1@4", time.monotonic())
            _wait(st, UNPLUG_AT_S)
            sim.unplug("GW", UNPLUG_S)
            _wait(st, STOP_S - UNPLUG_AT_S)
            # the technician ends the stop and carries the tag on while the cable is still out
            pulled.end_stop(time.monotonic())
            sim.tag_to_stop("T1", 4)
            pulled.begin_stop("T1@5", time.monotonic())
            _wait(st, 6.0)
            _wait(st, 4.0)
            pulled.end_stop(time.monotonic())
            # the buffered reports come in after the replug, wherever the tag is by then
            assert st.catch_up("GW", 60.0)
            _wait(st, 1.0)
            outages.settle()
        finally:
            st.close()
    return truth, calm.snapshot(), pulled.snapshot(), outages


def test_buffered_reports_keep_the_stops_scatter(recorded):
    truth, calm, pulled, _ = recorded
    ref = _stop_ranges(calm, "T1@4", truth)
    got = _stop_ranges(pulled, "T1@4", truth)
    assert len(ref) >= 8 and set(got) >= set(ref) - {a for a in ref if len(ref[a]) < 30}
    s_ref, s_got = _scatter(ref), _scatter(got)
    assert abs(s_got - s_ref) <= 0.10 * s_ref, (s_ref, s_got)
    # the reports measured while the cable was out are there (the device buffered them)
    n_ref = sum(len(v) for v in ref.values())
    assert sum(len(v) for v in got.values()) >= 0.8 * n_ref


def test_no_report_is_credited_to_the_wrong_stop(recorded):
    truth, _calm, pulled, _ = recorded
    for stop in ("T1@4", "T1@5"):
        per = _stop_ranges(pulled, stop, truth)
        assert len(per) >= 6
        for a, v in per.items():
            # no false outlier: every range within 0.5 m of where the tag stood
            assert np.max(np.abs(v)) < 0.5, (stop, a, float(np.max(np.abs(v))))


def test_the_outage_is_reported(recorded):
    _truth, _calm, _pulled, outages = recorded
    (o,) = outages.outages
    assert o.device == "GW" and o.back_s is not None
    assert abs(SPEED * (o.back_s - o.lost_s) - UNPLUG_S) < 2.0
    assert o.lost_events == 0
    assert "link was down" in o.text(SPEED) and "nothing lost" in o.text(SPEED)


def test_device_clock_places_events_by_their_sequence():
    """Heartbeats every second (uptime, seq): 11 sequence numbers per second here."""
    clock = DeviceClock(1.0)
    t0 = 1000.0
    hb = lambda seq, up_s: P.Heartbeat(seq, int(up_s * 1000), 0, 0, 0, True)  # noqa: E731
    assert clock.see(hb(0, 5.0), t0 + 5.02) == pytest.approx(t0 + 5.02)
    clock.see(hb(11, 6.0), t0 + 6.01)  # 0.01 s latency: the best so far
    # an event 5 after the heartbeat, received 20 s late (buffered across an unplug)
    msg = P.Boot(0, "DECA000000000001", 1, "A1", 1, 0)
    e = P.HeardHello(16, 1, "A1", 0, 0, (), P.RxDiag(-80, -81, 1, 1, 1, 1, 100, 1, 25.0))
    assert clock.see(e, t0 + 26.5) == pytest.approx(t0 + 0.01 + 6.0 + 5 / 11, abs=1e-9)
    # a reboot starts over: receive time until heartbeats are seen again
    clock.see(msg, t0 + 30)
    assert clock.see(e, t0 + 31) == t0 + 31


def test_device_clock_estimates_a_simulation_speed():
    """A device whose clock runs twice as fast as the host's (a simulation at speed 2)."""
    clock = DeviceClock()
    t0 = 50.0
    diag = P.RxDiag(-80, -81, 1, 1, 1, 1, 100, 1, 25.0)
    seq = 0
    for k in range(8):  # heartbeats every device second = 0.5 host s, 10 events between
        late = 0.004 + 0.003 * (k % 3)
        clock.see(P.Heartbeat(seq, 1000 * k + 3000, 0, 0, 0, True), t0 + 0.5 * k + late)
        seq += 11
    assert clock.rate == pytest.approx(2.0, rel=0.01)
    # 4 events after the last heartbeat (device 4/11 s = host 2/11 s), received 30 s late
    e = P.HeardHello(seq - 11 + 4, 1, "A1", 0, 0, (), diag)
    assert clock.see(e, t0 + 33.0) == pytest.approx(t0 + 3.5 + 2 / 11, abs=0.01)
    # a heartbeat that waited in a full buffer changes nothing
    clock.see(P.Heartbeat(seq, 1000 * 8 + 3000, 5000, 0, 0, True), t0 + 30.0)
    assert clock.rate == pytest.approx(2.0, rel=0.01)
