"""Other sites recorded the same way: another configuration, radio-only devices, drawn values,
hardware-delay pairs placed through the control channel, the tag parked at a stop."""

from __future__ import annotations

import math
from collections import defaultdict

import numpy as np
import pytest

from app.core.ranging.constants import SPEED_OF_LIGHT_AIR_M_S as C
from app.core.ranging.constants import TICK_S
from app.core.ranging.defaults import default_bias
from app.core.site.layout import parse_site
from app.link.recorder import Recorder
from app.link.sim import Simulator
from tests.link.simhelp import record_for

SITE = {
    "name": "held-out style", "seed": 424242,
    "uwb": {"channel": 2, "prf_mhz": 16, "preamble": 256, "data_rate_kbps": 850},
    "range_noise_m": 0.05,
    "devices": [
        {"id": "N1", "role": "anchor", "position": [0.0, 0.0, 2.5], "usb": True},
        {"id": "N2", "role": "anchor", "position": [14.0, 0.5, 2.8], "usb": True, "clock_ppm": -4.4},
        {"id": "N3", "role": "anchor", "position": [14.5, 9.0, 2.4], "usb": True, "hw_delay_ns": 0.9},
        {"id": "N4", "role": "anchor", "position": [0.5, 9.5, 3.1], "usb": False},
        {"id": "RADIO-ONLY-AN-05", "role": "anchor", "position": [7.0, 4.5, 2.6], "usb": False},
        {"id": "TAG", "role": "tag", "position": [3.0, 3.0, 1.0], "usb": True},
    ],
    "tag_path": [[3.0, 3.0, 1.0], [10.0, 6.0, 1.2]],
    "nlos": [{"from": "N1", "to": "N3", "extra_m": 1.2}],
}


def _responder_rows(rows):
    return [r for r in rows if r["side"] == "responder" and r["final_rx"] is not None]


def _ds_range(r):
    """Paper eq. 2 from the six timestamps (differences modulo 2^40) [m]."""
    w = 1 << 40
    ra, da = (r["resp_rx"] - r["poll_tx"]) % w, (r["final_tx"] - r["resp_rx"]) % w
    rb, db = (r["final_rx"] - r["resp_tx"]) % w, (r["resp_tx"] - r["poll_rx"]) % w
    return (ra * rb - da * db) / (ra + da + rb + db) * TICK_S * C


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("variant")
    site = parse_site(SITE)
    with Simulator(site, tmp / "ports", control_path=tmp / "ctl") as sim:
        rec = Recorder(list(sim.port_paths().values()), None)
        rec.open()
        sim.call({"cmd": "tag", "id": "TAG", "stop": 1})
        rec.t_parked = rec.clock() - rec.t0
        record_for(rec, 6.0)
        rec.close()
    return site, rec


def test_radio_only_devices_are_named_by_their_site_ids(run):
    site, rec = run
    names = {r["initiator"] for r in rec.kept} | {r["responder"] for r in rec.kept}
    assert {"N4", "RADIO-ONLY-AN-05"} <= names
    assert names <= {d.id for d in site.devices}
    assert rec.lost == 0


def test_clock_offsets_drawn_and_declared_are_reproduced(run):
    site, rec = run
    ppm = defaultdict(list)
    for r in _responder_rows(rec.kept):
        ra, da = r["resp_rx"] - r["poll_tx"], r["final_tx"] - r["resp_rx"]
        rb, db = r["final_rx"] - r["resp_tx"], r["resp_tx"] - r["poll_rx"]
        ppm[(r["initiator"], r["responder"])].append(1e6 * ((rb + db) % (1 << 40) / ((ra + da) % (1 << 40)) - 1))
    assert len(ppm) >= 15
    for (a, b), v in ppm.items():
        assert abs(np.median(v) - (site.device(b).clock_ppm - site.device(a).clock_ppm)) < 0.1, (a, b)


def test_ranges_follow_truth_delays_and_the_configurations_bias(run):
    site, rec = run
    co = default_bias(2, 16)
    tag_stop = site.tag_path[1]
    errs = defaultdict(list)
    for r in _responder_rows(rec.kept):
        a, b = site.device(r["initiator"]), site.device(r["responder"])
        if "tag" in (a.role, b.role) and r["time_s"] < rec.t_parked + 0.3:
            continue  # still walking to the stop
        pa = tag_stop if a.role == "tag" else a.position_m
        pb = tag_stop if b.role == "tag" else b.position_m
        rssi = r["rssi_dbm"]
        expected = (math.dist(pa, pb) + site.extra_m(a.id, b.id) + C * (a.hw_delay_ns + b.hw_delay_ns) * 1e-9 / 2
                    + co.a1 * math.tanh(co.a2 * (rssi + co.a3)) + co.a4)
        sigma = site.range_noise_m * math.sqrt(1 + 10 ** ((-90.0 - rssi) / 10))
        errs[(a.id, b.id)].append(((_ds_range(r) - expected), sigma))
        assert abs(r["range_m"] - _ds_range(r)) < 1e-3  # the device reports eq. 2
    for pair, v in errs.items():
        e = np.array([x[0] for x in v])
        s = np.mean([x[1] for x in v])
        tol = 4 * s / math.sqrt(len(e)) + 0.005
        if "N1" in pair and "N3" in pair:
            tol += 0.01  # NLOS: the bias is read at the attenuated level, still the declared extra
        assert abs(e.mean()) < tol, (pair, e.mean(), len(e))


def test_hardware_delay_pair_placed_and_measured_by_laser(tmp_path):
    site = parse_site(SITE)
    with Simulator(site, tmp_path / "ports") as sim:
        sim.call({"cmd": "place", "a": "N1", "b": "N2", "distance_m": 4.0})
        laser = sim.call({"cmd": "laser", "a": "N1", "b": "N2"})["distance_m"]
        assert abs(laser - 4.0) < 0.006
        rec = Recorder([sim.port_paths()["N2"]], None)
        rec.open()
        record_for(rec, 3.0)
        rec.close()
    co = default_bias(2, 16)
    x = site.device("N1").hw_delay_ns + site.device("N2").hw_delay_ns
    errs = [_ds_range(r) - 4.0 - C * x * 1e-9 / 2 - (co.a1 * math.tanh(co.a2 * (r["rssi_dbm"] + co.a3)) + co.a4)
            for r in _responder_rows(rec.kept) if {r["initiator"], r["responder"]} == {"N1", "N2"}]
    assert len(errs) > 20
    assert abs(np.mean(errs)) < 4 * 0.05 / math.sqrt(len(errs)) + 0.003


def test_nlos_links_follow_the_installed_positions():
    """A named NLOS link is NLOS only while both devices are installed: a device moved away
    (a calibration pair) has a clear line of sight, and moving it back restores the excess."""
    from app.core.site.layout import load_site
    from app.link.sim.aura import Network
    from app.resources import DEMO_SITE

    site = load_site(DEMO_SITE)
    net = Network(site)
    a, b = net.by_id["A1"].index, net.by_id["A3"].index
    extra = site.extra_m("A1", "A3")
    assert extra > 0.5
    installed = net.budget(a, b, 0.0)
    assert installed.path_m == pytest.approx(installed.distance_m + extra)
    home = list(net.positions[b])
    net.positions[b] = [net.positions[a][0] + 20.0, net.positions[a][1], net.positions[a][2]]
    net.invalidate()
    moved = net.budget(a, b, 0.0)
    assert moved.path_m == pytest.approx(moved.distance_m)
    assert moved.distance_m == pytest.approx(20.0)
    net.positions[b] = home
    net.invalidate()
    back = net.budget(a, b, 0.0)
    assert back.path_m == pytest.approx(back.distance_m + extra)
