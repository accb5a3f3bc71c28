"""Positions and calibrations written over the air through the gateway, with relay loss.

The simulator runs in-process on real pseudo-terminals; what the devices hold afterwards is
read from the simulator's truth, not from the host's own bookkeeping.
"""

from __future__ import annotations

import queue
import struct

import pytest

from app.core.site.layout import load_site
from app.errors import ProtocolError
from app.link import protocol as P
from app.link.framing import FrameDecoder
from app.link.reader import PortReader
from app.link.sim import Simulator
from app.resources import RESOURCES
from app.workflow.ota import Target, write_devices

SITE = RESOURCES / "sites" / "gateway.json"
CAL = P.CalibrationRecord(5, 64, 1.25, -0.375, -0.1021, 0.104, 75.85, 0.0, 16410, 1765000000)


def _targets(site):
    out = []
    for k, d in enumerate(site.devices):
        if d.usb:
            continue
        pos = tuple(v + 0.0123 * k for v in d.position_m) if d.role == "anchor" else None
        out.append(Target(d.id, d.short_addr, pos, CAL))
    return out


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    site = load_site(SITE)
    tmp = tmp_path_factory.mktemp("relay")
    with Simulator(site, tmp / "ports", speed=2.0) as sim:
        sim.call({"cmd": "relay", "loss": 0.2, "latency_s": 0.05, "deaf": ["A7"]})
        reader = PortReader(sim.port_paths()["GW"], queue.Queue(200_000)).start()
        try:
            # an attempt waits 1 s: on a loaded machine the simulator lags, and a shorter wait
            # turns its late answers into losses (the 20 % relay loss makes the retries)
            results = write_devices(reader, _targets(site), gateway="GW", timeout_s=1.0)
        finally:
            reader.stop()
        truth = {d["id"]: d for d in sim.call({"cmd": "truth"})["site"]["devices"]}
        stats = sim.call({"cmd": "relay"})
    return site, results, truth, stats


def test_every_radio_only_device_holds_what_was_written(written):
    site, results, truth, stats = written
    targets = {t.id: t for t in _targets(site)}
    assert [w.id for w in results] == list(targets)  # one outcome per device, nothing skipped
    for w in results:
        if w.id == "A7":
            continue
        assert w.ok, w.text()
        t = targets[w.id]
        held = truth[w.id]
        if t.position_m is not None:
            assert held["stored_position_mm"] == [round(v * 1000) for v in t.position_m]
        else:
            assert held["stored_position_mm"] is None  # the tag gets no position
        (rec,) = held["stored_calibration"]
        assert rec["hw_delay_ns"] == pytest.approx(-0.375) and rec["antenna_delay_ticks"] == 16410
    # 20 % loss each way did happen, and was overcome by retries
    assert stats["lost"] > 0.15 * stats["sent"]
    assert sum(w.retries for w in results) > 0


def test_a_device_that_never_answers_is_named(written):
    _site, results, truth, _stats = written
    (a7,) = [w for w in results if w.id == "A7"]
    assert not a7.ok
    assert a7.message.startswith("A7: no answer through GW to 'write position'")
    assert truth["A7"]["stored_position_mm"] is None


def test_relay_frames():
    inner = P.WritePosition(7, 1500, -2500, 4100)
    msg = P.Relay(3, 0x5A3C, inner)
    assert msg.payload() == struct.pack("<HHB", 3, 0x5A3C, 0x0F) + struct.pack("<Hiii", 7, 1500, -2500, 4100)
    (t, p), = FrameDecoder().feed(msg.encode())
    assert t == 0x0E and P.decode_message(t, p) == msg
    rep = P.RelayReply(3, 0x5A3C, P.Position(7, P.Status.OK, 1500, -2500, 4100))
    assert P.decode_message(0x44, rep.payload()) == rep
    with pytest.raises(ProtocolError, match="cannot be relayed"):
        P.decode_message(0x0E, struct.pack("<HHB", 3, 1, 0x0E) + msg.payload())
