"""The collector: one row per exchange, DS-TWR from the timestamps, tag stops by time."""

from __future__ import annotations

import numpy as np
import pytest

from app.core.ranging.constants import SPEED_OF_LIGHT_AIR_M_S, TICK_S, WRAP_40
from app.workflow.collect import Collector


def _row(a, b, tof, *, t, side="responder", offset=123_456_789, db=40_000, da=35_000,
         start=2_000_000, rssi=-80.0, wrap=False):
    """A DS-TWR exchange with a time of flight of ``tof`` ticks and equal clocks (eq. 2 gives
    exactly ``tof``); the responder's counter is ``offset`` ahead of the initiator's."""
    poll_tx = (WRAP_40 - 50_000) if wrap else start
    poll_rx = poll_tx + tof + offset
    resp_tx = poll_rx + db
    resp_rx = resp_tx + tof - offset
    final_tx = resp_rx + da
    final_rx = final_tx + tof + offset
    stamps = [v % WRAP_40 for v in (poll_tx, poll_rx, resp_tx, resp_rx, final_tx, final_rx)]
    row = dict(zip(("poll_tx", "poll_rx", "resp_tx", "resp_rx", "final_tx", "final_rx"), stamps))
    if side == "initiator":
        row.update(poll_rx=None, resp_tx=None, final_rx=None)
    row.update(initiator=a, responder=b, time_s=t, side=side, rssi_dbm=rssi,
               range_m=tof * TICK_S * SPEED_OF_LIGHT_AIR_M_S, reported_ppm=0.5)
    return row


def test_ds_twr_of_every_responder_report_follows_eq_2():
    c = Collector(["A1", "A2", "A3"])
    tofs = [640, 1280, 2000]
    c.add([_row("A1", "A2", tofs[0], t=0.1), _row("A2", "A3", tofs[1], t=0.2),
           _row("A3", "A1", tofs[2], t=0.3, wrap=True)])
    ex = c.snapshot()
    assert len(ex) == 3 and ex.ds.all()
    np.testing.assert_allclose(ex.range_m, np.array(tofs) * TICK_S * SPEED_OF_LIGHT_AIR_M_S, atol=1e-9)
    np.testing.assert_allclose(ex.ppm, 0.0, atol=1e-6)
    assert [ex.ids[i] for i in ex.a] == ["A1", "A2", "A3"]


def test_initiator_reports_are_kept_only_for_responders_without_usb():
    c = Collector(["A1", "A2"])
    c.add([_row("A1", "A2", 640, t=0.1, side="initiator"),      # A2 reports it itself
           _row("A1", "R9", 900, t=0.2, side="initiator")])     # R9 is heard, not on USB
    ex = c.snapshot()
    assert len(ex) == 1 and ex.ids[ex.b[0]] == "R9" and not ex.ds[0]
    assert ex.range_m[0] == pytest.approx(900 * TICK_S * SPEED_OF_LIGHT_AIR_M_S)


def test_tag_exchanges_get_the_stop_after_the_settling_time():
    c = Collector(["A1", "A2", "T1"], ["T1"], settle_s=0.3)
    c.begin_stop("T1@1", 10.0)
    c.end_stop(20.0)
    c.begin_stop("T1@2", 30.0)
    rows = [_row("A1", "T1", 700, t=10.1), _row("T1", "A2", 700, t=10.5),
            _row("A1", "A2", 700, t=15.0), _row("A1", "T1", 700, t=25.0),
            _row("A2", "T1", 700, t=31.0)]
    c.add(rows, t0=0.0)
    ex = c.snapshot()
    names = [ex.stops[k] if k >= 0 else None for k in ex.stop]
    assert names == [None, "T1@1", None, None, "T1@2"]


def test_recorder_start_time_is_added_and_snapshots_are_read_only():
    c = Collector(["A1", "A2"])
    c.add([_row("A1", "A2", 640, t=1.5)], t0=100.0)
    ex = c.snapshot()
    assert ex.time_s[0] == pytest.approx(101.5)
    with pytest.raises(ValueError):
        ex.range_m[0] = 0.0
    assert c.snapshot() is ex  # nothing new: the same snapshot
    c.add([_row("A2", "A1", 640, t=2.0)])
    assert len(c.snapshot()) == 2 and len(ex) == 1


def test_rows_without_the_final_or_of_other_kinds_are_ignored():
    c = Collector(["A1", "A2"])
    partial = _row("A1", "A2", 640, t=0.1)
    partial["final_rx"] = None
    assert c.add([partial, {"side": "initiator", "responder": "A2"}]) == 0
    assert len(c.snapshot()) == 0
