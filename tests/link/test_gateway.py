"""A real installation: most devices radio-only, one gateway on USB.

Recordings run over real pseudo-terminals with the simulator in-process; the expected
ranges come from the site (positions, hardware delays) and the paper's bias shape (eq. 8)
with the coefficients the simulator reports as truth, never from the recorded data.
"""

from __future__ import annotations

import csv
import json
import math
import queue
import time
from collections import defaultdict

import numpy as np
import pytest

from app.core.site.layout import parse_site
from app.link import protocol as P
from app.link.device import DeviceClient
from app.link.reader import PortReader, Received
from app.link.recorder import CsvSpool, Recorder
from app.link.sim import Simulator
from app.link.sim.ptyport import USB_CDC_BYTES_PER_S
from app.resources import RESOURCES
from tests.link.simhelp import installation_site, record_for

C = 299_702_547.0
SPEED = 2.0
RECORD_SIM_S = 20.0
GATEWAY_SITE = RESOURCES / "sites" / "gateway.json"


def _shipped_site_two_usb_anchors():
    doc = json.loads(GATEWAY_SITE.read_text())
    for d in doc["devices"]:
        if d["id"] in ("A1", "A2"):
            d["usb"] = True
    return parse_site(doc, str(GATEWAY_SITE))


def _record(site, tmp, seconds_sim: float, speed: float = SPEED):
    with Simulator(site, tmp / "ports", speed=speed) as sim:
        sim.call({"cmd": "tag", "id": "T1", "stop": 0})
        paths = sim.port_paths()
        spool = CsvSpool(tmp / "exchanges.csv")
        rec = Recorder(list(paths.values()), None, sink=spool)
        infos = rec.open()
        for r in rec.readers:  # the gateway reports the Finals only: all a range needs
            if infos[r.name].role == P.Role.LISTENER:
                DeviceClient(r).set_monitor(P.Monitor.FINALS)
        try:
            record_for(rec, seconds_sim / speed)
            # counted while the host still reads (after it stops, the device keeps buffering)
            stats = sim.call({"cmd": "stats"})
        finally:
            rec.close()
            spool.finish()
        truth = sim.call({"cmd": "truth"})["site"]
    with (tmp / "exchanges.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    return rows, truth, stats, rec


@pytest.fixture(scope="module", params=["shipped", 11, 23])
def recorded(request, tmp_path_factory):
    site = _shipped_site_two_usb_anchors() if request.param == "shipped" else installation_site(request.param)
    tmp = tmp_path_factory.mktemp(f"gw{request.param}")
    return (site, *_record(site, tmp, RECORD_SIM_S))


def _expected_m(truth: dict, a: str, b: str, rssi_dbm: np.ndarray) -> np.ndarray:
    """distance + c (X_a + X_b) / 2 + bias (eq. 8, the simulator's true coefficients)."""
    dev = {d["id"]: d for d in truth["devices"]}
    d = math.dist(dev[a]["position_now"], dev[b]["position_now"])
    hw = C * 0.5 * (dev[a]["hw_delay_ns"] + dev[b]["hw_delay_ns"]) * 1e-9
    k = truth["bias"]
    return d + hw + k["a1"] * np.tanh(k["a2"] * (rssi_dbm + k["a3"])) + k["a4"]


def _pair_errors(rows, truth, ids_a, ids_b):
    """Median (range - expected) per pair [m] of the rows that carry a usable range."""
    per = defaultdict(list)
    for r in rows:
        if r["side"] != "responder" and not r["reported_ppm"]:
            continue  # an initiator's first exchange of a pair: eq. 1 without the clock factor
        a, b = r["initiator"], r["responder"]
        if (a in ids_a and b in ids_b) or (a in ids_b and b in ids_a):
            per[tuple(sorted((a, b)))].append((float(r["range_m"]), float(r["rssi_dbm"])))
    out = {}
    for (a, b), v in per.items():
        v = np.array(v)
        out[(a, b)] = float(np.median(v[:, 0] - _expected_m(truth, a, b, v[:, 1])))
    return out


def test_gateway_recording_holds_the_line_of_sight_anchor_pairs(recorded):
    site, rows, truth, _stats, rec = recorded
    anchors = [d.id for d in site.devices if d.role == "anchor"]
    usb = {d.id for d in site.devices if d.usb}
    assert len(usb & set(anchors)) == 2 and "T1" not in usb
    nlos = {frozenset((n.a, n.b)) for n in site.nlos}
    los = [(a, b) for k, a in enumerate(anchors) for b in anchors[k + 1:] if frozenset((a, b)) not in nlos]
    err = _pair_errors(rows, truth, set(anchors), set(anchors))
    held = [p for p in los if tuple(sorted(p)) in err and abs(err[tuple(sorted(p))]) < 0.25]
    assert len(held) >= 0.9 * len(los), (len(held), len(los), err)
    # Most of them have no end on USB: only the gateway's overheard Finals carry them.
    radio_only = [p for p in held if not set(p) & usb]
    assert len(radio_only) >= 0.6 * len(los)
    over_air = {tuple(sorted((r["initiator"], r["responder"]))) for r in rows if r["over_air"] == "1"}
    assert all(tuple(sorted(p)) in over_air for p in radio_only)
    assert rec.lost == 0


def test_the_radio_only_tags_exchanges_reach_the_laptop(recorded):
    site, rows, truth, _stats, _rec = recorded
    anchors = {d.id for d in site.devices if d.role == "anchor"}
    err = _pair_errors(rows, truth, {"T1"}, anchors)
    assert len(err) >= 8
    good = [p for p, e in err.items() if abs(e) < 0.25]
    assert len(good) >= 0.9 * len(err), err
    assert any(r["over_air"] == "1" and "T1" in (r["initiator"], r["responder"]) for r in rows)


def test_rows_keep_the_best_report_of_each_exchange(recorded):
    site, rows, _truth, _stats, _rec = recorded
    usb = {d.id for d in site.devices if d.usb}
    keys = [(r["initiator"], r["responder"], r["slot"], r["poll_tx"]) for r in rows]
    assert len(keys) == len(set(keys))
    # between two USB anchors the responder's own report (six timestamps) wins where there
    # is one; a responder that missed the Final has none, and reports still on their way
    # when the recording stops are not waited for: then the initiator's report stands
    # (88 % responder reports seen on a loaded machine, 90+ % otherwise)
    both = [r for r in rows if r["initiator"] in usb and r["responder"] in usb]
    assert both and sum(r["side"] == "responder" for r in both) >= 0.8 * len(both)
    relayed = [r for r in rows if r["over_air"] == "1"]
    assert relayed and all(r["poll_tx"] and r["resp_rx"] and r["final_tx"] and not r["poll_rx"] for r in relayed)
    assert all(r["reporter"] == "GW" for r in relayed)


def test_the_gateway_writes_within_a_usb_cdc_link(recorded):
    _site, _rows, _truth, stats, _rec = recorded
    gw = stats["devices"]["GW"]
    # never dropped for want of link capacity while the host was recording
    assert gw["dropped"]["total"] == 0, gw["dropped"]
    assert gw["port"]["written_bytes"] <= USB_CDC_BYTES_PER_S * stats["sim_time_s"]
    # and it carried the whole network's ranging: about one Final per slot
    assert gw["generated"] > 0.5 * stats["network"]["slots"]


def test_an_anchor_in_monitor_mode_is_a_gateway(tmp_path):
    site = installation_site(5, usb_anchors=("A1",), gateway=False)
    with Simulator(site, tmp_path / "ports", speed=SPEED) as sim:
        path = sim.port_paths()["A1"]
        q: queue.Queue = queue.Queue(200_000)
        reader = PortReader(path, q).start()
        try:
            dev = DeviceClient(reader)
            finals = []

            def drain():
                # bounded: a fast simulator can keep the queue from ever running empty
                stop = time.monotonic() + 0.5
                while time.monotonic() < stop:
                    try:
                        it = q.get(timeout=0.05)
                    except queue.Empty:
                        return
                    if isinstance(it, Received) and isinstance(it.message, P.OverheardFinal):
                        finals.append(it.message)

            drain()
            assert not finals  # an anchor reports only its own exchanges by default
            dev.set_monitor(P.Monitor.FINALS)
            end, wall_end = sim.sim_time() + 3.0, time.monotonic() + 60.0
            while sim.sim_time() < end:
                assert time.monotonic() < wall_end, "the simulated clock stopped"
                drain()
            assert sim.call({"cmd": "truth"})["site"]["devices"][0]["monitor"] == 1
            dev.identify(4)
            truth = sim.call({"cmd": "truth"})["site"]["devices"][0]
            assert truth["identify_count"] == 1 and truth["identifying"]
        finally:
            reader.stop()
    pairs = {(m.initiator, e.responder) for m in finals for e in m.entries}
    assert len({p for p in pairs if "A1" not in p}) >= 20
    assert all(m.initiator != "A1" for m in finals)  # its own slots come as its Exchange reports
