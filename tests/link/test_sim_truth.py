"""Recorded exchanges reproduce the site's truth: clock offsets, distances, delays, bias, noise.

The simulator runs in-process on real pseudo-terminals; the recorder reads them through
pyserial; the CSV goes through the real ``uwbc twr``. Expected values come from the site
file and the paper's formulas, not from the simulator's internals.
"""

from __future__ import annotations

import csv
import math
from collections import defaultdict

import numpy as np
import pytest

from app.core.ranging.defaults import default_bias
from app.core.site.layout import load_site
from app.link.recorder import CsvSpool, Recorder
from app.link.sim import Simulator
from app.resources import DEMO_SITE
from tests.helpers import run_uwbc
from tests.link.simhelp import record_for

C = 299_702_547.0


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("truth")
    site = load_site(DEMO_SITE)
    with Simulator(site, tmp / "ports") as sim:
        paths = sim.port_paths()
        spool = CsvSpool(tmp / "exchanges.csv")
        # The listener's overheard traffic is not needed here (test_faults records it).
        rec = Recorder([p for dev, p in paths.items() if dev != "L1"], None, sink=spool)
        infos = rec.open()
        try:
            record_for(rec, 8.0)
        finally:
            rec.close()
            spool.finish()
        stats = sim.call({"cmd": "stats"})
    out = tmp / "twr.csv"
    proc = run_uwbc("twr", tmp / "exchanges.csv", "-o", out)
    assert proc.returncode == 0, proc.stderr
    with out.open() as fh:
        rows = list(csv.DictReader(fh))
    return site, rows, rec, infos, stats


def test_every_usb_device_answers_with_its_identity(recorded):
    site, _rows, rec, infos, _ = recorded
    by_label = {i.label: i for i in infos.values()}
    assert set(by_label) == {d.id for d in site.usb_devices} - {"L1"}
    for d in site.usb_devices[:-1]:
        assert by_label[d.id].eui64 == d.eui64
        assert by_label[d.id].short_addr == d.short_addr


def test_nothing_lost_and_ids_are_site_ids(recorded):
    site, rows, rec, _, stats = recorded
    assert rec.lost == 0
    assert all(s["dropped"]["total"] == 0 for s in stats["devices"].values())
    ids = {d.id for d in site.devices}
    assert {r["initiator"] for r in rows} <= ids and {r["responder"] for r in rows} <= ids
    keys = [(r["initiator"], r["responder"], r["slot"], r["poll_tx"]) for r in rows]
    assert len(keys) == len(set(keys))  # each exchange once
    assert len(rows) > 2000


def _complete(rows):
    return [r for r in rows if r["side"] == "responder" and r["ds_twr_m"]]


def test_responder_ppm_reproduces_declared_clock_offsets(recorded):
    site, rows, *_ = recorded
    ppm = defaultdict(list)
    for r in _complete(rows):
        ppm[(r["initiator"], r["responder"])].append(float(r["responder_ppm"]))
    assert len(ppm) >= 60
    for (a, b), values in ppm.items():
        declared = site.device(b).clock_ppm - site.device(a).clock_ppm
        assert abs(np.median(values) - declared) < 0.1, (a, b, np.median(values), declared)


def test_los_anchor_ranges_are_truth_plus_delays_plus_bias_with_declared_noise(recorded):
    site, rows, *_ = recorded
    b = default_bias(site.uwb.channel, site.uwb.prf_mhz)
    res = defaultdict(list)
    z = []
    for r in _complete(rows):
        a, bb = site.device(r["initiator"]), site.device(r["responder"])
        if a.role != "anchor" or bb.role != "anchor" or site.extra_m(a.id, bb.id) > 0:
            continue
        rssi = float(r["rssi_dbm"])
        true = math.dist(a.position_m, bb.position_m)
        expected = (true + C * (a.hw_delay_ns + bb.hw_delay_ns) * 1e-9 / 2
                    + b.a1 * math.tanh(b.a2 * (rssi + b.a3)) + b.a4)
        sigma = site.range_noise_m * math.sqrt(1 + 10 ** ((-90.0 - rssi) / 10))  # docs/simulator.md
        err = float(r["ds_twr_m"]) - expected
        res[(a.id, bb.id)].append((err, sigma))
        z.append(err / sigma)
    assert len(res) >= 40
    for pair, values in res.items():
        e = np.array([v[0] for v in values])
        s = np.array([v[1] for v in values])
        assert abs(e.mean()) < 4 * s.mean() / math.sqrt(len(e)) + 0.003, (pair, e.mean(), len(e))
    z = np.array(z)
    assert 0.85 < z.std() < 1.15
    assert abs(z.mean()) < 0.1


def test_nlos_links_read_long(recorded):
    site, rows, *_ = recorded
    errs = []
    for r in _complete(rows):
        if {r["initiator"], r["responder"]} == {"A1", "A3"}:
            a, bb = site.device("A1"), site.device("A3")
            errs.append(float(r["ds_twr_m"]) - math.dist(a.position_m, bb.position_m))
    assert errs and np.median(errs) > 0.6  # declared extra_m 0.8 (plus delays and bias)
