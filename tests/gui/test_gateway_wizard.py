"""The wizard's autopilot commissions the gateway site: every anchor and the tag radio-only,
one listener on USB. The same checks against the site's truth as ``uwbc commission`` on it
(tests/test_commission_gateway.py): bench identities, free anchors, stored hardware delays,
tag stops, NLOS outliers, positions and calibrations written over the air."""

from __future__ import annotations

import json

import pytest

import tests.test_commission_gateway as cli
from app.core.site.layout import load_site
from tests.helpers import run_uwbc


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("wizard_gw")
    out, db = tmp / "shots", tmp / "calibration.db"
    proc = run_uwbc("wizard", "--simulate", cli.SITE, "--autopilot", "--screenshots", out,
                    "--db", db, "--speed", "4", "--stop-seconds", "2", timeout=600,
                    env={"QT_QPA_PLATFORM": "offscreen"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    return {"out": out, "db": db, "proc": proc, "site": load_site(cli.SITE),
            "result": json.loads((out / "result.json").read_text())}


def test_the_radio_only_devices_went_through_the_bench(run):
    cli.test_the_site_is_radio_only_but_the_gateway(run)


def test_free_anchors_are_located_and_inside_their_3_sigma(run):
    cli.test_free_anchors_are_located(run)


def test_every_hardware_delay_is_stored_within_0_1_ns(run):
    cli.test_every_hardware_delay_is_stored_within_0_1_ns(run)


def test_tag_stops_and_nlos_links(run):
    cli.test_tag_stops_are_found_where_the_tag_stood(run)
    cli.test_the_nlos_links_are_the_outliers(run)


def test_positions_and_calibrations_are_written_over_the_air(run):
    cli.test_positions_and_calibrations_are_written_over_the_air(run)
    assert (run["out"] / "verification.csv").exists()
    accepted = json.loads((run["out"] / "result.json").read_text())["acceptance"]
    assert accepted["ok"] is True, accepted
