"""``uwbc commission --simulate`` on the gateway site: every anchor and the tag radio-only.

Truth comes from the site file (``load_site`` fills in the drawn properties from the seed) and
the paper's formulas, never from the estimates.
"""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from app.core.ranging.constants import SPEED_OF_LIGHT_AIR_M_S
from app.core.ranging.defaults import default_bias
from app.core.site.layout import load_site
from app.resources import RESOURCES
from tests.helpers import run_uwbc

SITE = RESOURCES / "sites" / "gateway.json"
SURVEY = RESOURCES / "sites" / "gateway_survey.csv"
FAST = ("--speed", "2", "--stop-seconds", "2", "--pair-exchanges", "40")


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("commission_gw")
    out, db = tmp / "out", tmp / "calibration.db"
    proc = run_uwbc("commission", "--simulate", SITE, "--survey", SURVEY, "-o", out, "--db", db,
                    *FAST, timeout=400)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return {"out": out, "db": db, "proc": proc, "site": load_site(SITE),
            "result": json.loads((out / "result.json").read_text())}


def _rows(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_the_site_is_radio_only_but_the_gateway(run):
    site = run["site"]
    assert [d.id for d in site.devices if d.usb] == ["GW"]
    err = run["proc"].stderr
    # every radio-only device went through the bench and was made to blink
    for d in site.devices:
        if not d.usb:
            assert f"bench: {d.id:<5} EUI {d.eui64}" in err


def test_free_anchors_are_located(run):
    site = run["site"]
    surveyed = {r["id"] for r in _rows(SURVEY) if r["x"]}
    inside = total = free = 0
    for d in run["result"]["devices"]:
        if d["role"] != "anchor":
            continue
        err = np.array(d["position"]) - np.array(site.device(d["id"]).position_m)
        sd = np.sqrt(np.diag(np.array(d["covariance"])))
        inside += int(np.sum(np.abs(err) <= 3 * sd))
        total += 3
        if d["id"] not in surveyed:
            free += 1
            assert math.hypot(err[0], err[1]) < 0.10, (d["id"], err)
            assert float(np.linalg.norm(err)) < 0.25, (d["id"], err)
    assert free == 6
    assert inside >= 0.9 * total, (inside, total)


def test_every_hardware_delay_is_stored_within_0_1_ns(run):
    """Stored X = the site's X + a4 / c (the delays absorb the shipped bias shift a4 of eq. 8)."""
    site = run["site"]
    shift_ns = default_bias(5, 64).a4 / SPEED_OF_LIGHT_AIR_M_S * 1e9
    proc = run_uwbc("devices", "--db", run["db"], "--csv")
    assert proc.returncode == 0, proc.stderr
    rows = {r["id"]: r for r in csv.DictReader(proc.stdout.splitlines())}
    assert set(rows) == {d.id for d in site.devices}
    for d in site.devices:
        if d.role not in ("anchor", "tag"):
            continue
        r = rows[d.id]
        assert r["eui"] == d.eui64
        assert abs(float(r["hw_delay_ns"]) - (d.hw_delay_ns + shift_ns)) < 0.1, (d.id, r["hw_delay_ns"])


def test_tag_stops_are_found_where_the_tag_stood(run):
    path = run["site"].tag_path
    stops = [d for d in run["result"]["devices"] if d["role"] == "tag"]
    assert len(stops) == len(path)
    for d in stops:
        k = int(d["id"].split("@")[1]) - 1
        err = np.array(d["position"]) - np.array(path[k])
        assert math.hypot(err[0], err[1]) < 0.10 and abs(err[2]) < 0.25, (d["id"], err)


def test_the_nlos_links_are_the_outliers(run):
    found = {frozenset((o["from"], o["to"])) for o in run["result"]["outliers"]}
    declared = {frozenset((n.a, n.b)) for n in run["site"].nlos}
    assert declared <= found
    assert len(found) <= len(declared) + 1  # at most one false rejection


def test_positions_and_calibrations_are_written_over_the_air(run):
    site = run["site"]
    rows = {r["device"]: r for r in _rows(run["out"] / "over_air.csv")}
    assert set(rows) == {d.id for d in site.devices if not d.usb}
    assert all(r["ok"] == "1" and "read back equal" in r["message"] for r in rows.values()), rows
    assert "11 of 11 device(s) hold their position and calibration" in run["proc"].stderr


def test_a_gateway_that_hears_nobody_is_one_clear_line(tmp_path):
    doc = json.loads(SITE.read_text())
    for d in doc["devices"]:
        if d["id"] == "GW":
            d["position"] = [400.0, 12.0, 2.0]  # in the car park, far out of radio range
    site = tmp_path / "far.json"
    site.write_text(json.dumps(doc))
    proc = run_uwbc("commission", "--simulate", site, "--survey", SURVEY, "-o", tmp_path / "out",
                    "--db", tmp_path / "db.sqlite", *FAST, timeout=200)
    assert proc.returncode == 3, proc.stderr[-2000:]
    last = proc.stderr.strip().splitlines()[-1]
    assert "GW hears no ranging device" in last and "radio range" in last
    assert "Traceback" not in proc.stderr


def test_a_site_with_two_anchors_and_a_listener_on_usb(tmp_path):
    """Eight of ten anchors and the tag radio-only, two anchors and a listener on USB (another
    hall than the shipped one): the USB anchors range by command, the others are switched on
    and off by the technician; the same quality and every radio-only device written."""
    from app.core.site.layout import site_to_json
    from tests.link.simhelp import installation_site

    site = installation_site(11)
    site_path, survey = tmp_path / "site.json", tmp_path / "survey.csv"
    site_path.write_text(json.dumps(site_to_json(site)))
    surveyed = ("A1", "A4", "A6", "A9")
    survey.write_text("id,x,y,z\n" + "".join(
        "{},{:.3f},{:.3f},{:.3f}\n".format(d, *site.device(d).position_m) for d in surveyed))
    out, db = tmp_path / "out", tmp_path / "db.sqlite"
    proc = run_uwbc("commission", "--simulate", site_path, "--survey", survey, "-o", out,
                    "--db", db, *FAST, timeout=400)
    assert proc.returncode == 0, proc.stderr[-3000:]
    doc = json.loads((out / "result.json").read_text())
    inside = total = 0
    for d in doc["devices"]:
        if d["role"] != "anchor":
            continue
        err = np.array(d["position"]) - np.array(site.device(d["id"]).position_m)
        inside += int(np.sum(np.abs(err) <= 3 * np.sqrt(np.diag(np.array(d["covariance"])))))
        total += 3
        if d["id"] not in surveyed:
            assert math.hypot(err[0], err[1]) < 0.10 and float(np.linalg.norm(err)) < 0.25, d["id"]
    assert inside >= 0.9 * total, (inside, total)
    rows = {r["device"]: r for r in _rows(out / "over_air.csv")}
    assert set(rows) == {d.id for d in site.devices if not d.usb}
    assert all(r["ok"] == "1" for r in rows.values()), rows
    run_check = {"db": db, "site": site}
    test_every_hardware_delay_is_stored_within_0_1_ns(run_check)
