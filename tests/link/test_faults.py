"""Unplug, garbage, dropped bytes, reboot: the recording continues and loss is exact."""

from __future__ import annotations

import numpy as np
import pytest

from app.core.ranging.constants import TICK_S, WRAP_40

from app.core.site.layout import load_site
from app.link.recorder import Recorder
from app.link.sim import Simulator
from app.resources import DEMO_SITE
from app.store import CalibrationStore
from tests.link.simhelp import pump, record_for


@pytest.fixture
def sim(tmp_path):
    # A small device buffer, so a short unplug overflows it and loss is not trivially zero.
    with Simulator(load_site(DEMO_SITE), tmp_path / "ports", buffer_events=150) as s:
        yield s


def _dropped(sim, dev):
    return sim.call({"cmd": "stats"})["devices"][dev]["dropped"]


def _dropped_between(sim, dev, boot, first, last):
    """Events the simulator lost that the host could see as gaps (inside its received range)."""
    seqs = sim.call({"cmd": "stats", "seqs": True})["devices"][dev]["dropped_seqs"]
    return sum(1 for b, q in seqs if b == boot and first < q < last)


def test_unplug_replug_and_line_faults_lose_exactly_what_the_simulator_dropped(sim, tmp_path):
    store = CalibrationStore(tmp_path / "cal.db")
    sid = store.begin_session(kind="record")
    paths = sim.port_paths()
    use = ["A1", "A2", "L1"]
    rec = Recorder([paths[d] for d in use], store.journal(sid))
    infos = rec.open()
    a1 = rec.state[paths["A1"]]
    record_for(rec, 1.0)
    t_unplug = rec.clock() - rec.t0
    sim.call({"cmd": "drop_byte", "id": "A2", "count": 3})
    sim.call({"cmd": "garbage", "id": "A2", "n": 200})
    sim.call({"cmd": "garbage", "id": "L1", "n": 40, "inside": True})
    sim.call({"cmd": "unplug", "id": "A1", "seconds": 1.5})
    pump(rec, lambda: a1.disconnects >= 1, 10, "A1 to vanish")
    pump(rec, lambda: a1.connected, 20, "A1 to come back")
    t_back = rec.clock() - rec.t0
    record_for(rec, 1.0)
    rec.close()
    rec.journal.close()
    for dev in use:
        st = rec.state[paths[dev]]
        boot = infos[paths[dev]].boot_count
        assert st.loss.lost == _dropped_between(sim, dev, boot, st.loss.first, st.loss.last), dev
    assert _dropped(sim, "A1")["overflow"] > 0  # the unplug outlasted the device buffer
    assert _dropped(sim, "A2")["corrupted"] == 3 and _dropped(sim, "L1")["corrupted"] == 1
    reader_a2 = next(r for r in rec.readers if r.name == paths["A2"])
    assert reader_a2.decoder.stats.rejected >= 3
    rows = store.session_exchanges(sid)
    assert len(rows) == rec.reports
    a1_times = [r["time_s"] for r in rows if r["reporter"] == "A1"]
    assert min(a1_times) < t_unplug and max(a1_times) > t_back
    links = [e for e in store.session_events(sid) if e["kind"] == "link"]
    assert [e["payload"]["connected"] for e in links if e["reporter"] == "A1"][:2] == [False, True]
    store.close()


def test_reboot_restarts_the_sequence_without_counting_loss(sim):
    paths = sim.port_paths()
    rec = Recorder([paths["A4"]], None)
    infos = rec.open()
    before = infos[paths["A4"]].boot_count
    record_for(rec, 0.5)
    sim.call({"cmd": "reboot", "id": "A4"})
    st = rec.state[paths["A4"]]
    pump(rec, lambda: st.loss.boots >= 1, 10, "the Boot event")
    record_for(rec, 0.5)
    rec.close()
    after = sim.call({"cmd": "stats"})["devices"]["A4"]["boot_count"]
    assert st.loss.lost == _dropped_between(sim, "A4", after, st.loss.first, st.loss.last)
    assert sim.call({"cmd": "stats"})["devices"]["A4"]["boot_count"] == before + 1


def test_clock_jump_moves_one_device_clock(sim):
    """After a jump of half the 40-bit range, A1's timestamps are offset by it; ranges are not."""
    paths = sim.port_paths()
    rec = Recorder([paths["A2"]], None)
    rec.open()
    record_for(rec, 0.7)
    t_jump = rec.clock() - rec.t0
    sim.call({"cmd": "clock_jump", "id": "A1", "ticks": 1 << 39})
    record_for(rec, 0.7)
    rec.close()
    assert rec.lost == 0
    rows = [r for r in rec.kept if r["initiator"] == "A1" and r["side"] == "responder"]

    def offset(r):  # A1's clock reading minus host time, in ticks, mod 2^40
        return (r["poll_tx"] - round(r["time_s"] / TICK_S)) % WRAP_40

    early = [offset(r) for r in rows if r["time_s"] < t_jump - 0.1]
    late = [offset(r) for r in rows if r["time_s"] > t_jump + 0.3]
    assert early and late
    shift = (np.median(late) - np.median(early)) % WRAP_40
    assert abs(shift - (1 << 39)) < 0.1 / TICK_S  # host arrival jitter is well below 0.1 s
    assert all(abs(r["range_m"] - rows[0]["range_m"]) < 0.5 for r in rows)  # differences unaffected
