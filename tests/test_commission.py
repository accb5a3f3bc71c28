"""``uwbc commission`` end to end on the demo site, checked against the site's ground truth.

The simulator serves the devices on pseudo-terminals; the command talks to them through the
real serial stack. Truth comes from the site file (``app.core.site.layout.load_site`` fills in the
drawn properties from the seed) and the paper's formulas, never from the estimates.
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
from app.resources import DEMO_SITE, DEMO_SURVEY
from tests.helpers import DEMO_FAST, copy_db, run_uwbc

FAST = DEMO_FAST  # the shared run's options (tests/conftest.py: demo_commission)
FILES = ("result.json", "anchors.csv", "anchors.json", "anchors.yaml", "heatmap.csv",
         "heatmap.png", "ranges.csv", "device_calibration.csv", "pairs.csv")
#: chi-square quantile for 3 degrees of freedom at 99.73 % (the "3-sigma" ellipsoid).
CHI2_3_3SIGMA = 14.16


@pytest.fixture(scope="module")
def run(demo_commission):
    """The shared demo run (tests/conftest.py: demo_commission: options FAST, with
    verification points after the solve)."""
    out = demo_commission["out"]
    return {**demo_commission, "site": load_site(DEMO_SITE),
            "result": json.loads((out / "result.json").read_text())}


def _rows(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_every_output_file_is_written_and_readable(run):
    out = run["out"]
    for name in FILES:
        assert (out / name).stat().st_size > 0, name
    doc = run["result"]
    assert {"devices", "outliers", "sigma_uwb_m", "warnings"} <= set(doc)
    anchors = _rows(out / "anchors.csv")
    assert [r["id"] for r in anchors] == [f"A{k}" for k in range(1, 9)]  # sorted by id
    assert list(anchors[0]) == ["id", "x", "y", "z", "sigma_x", "sigma_y", "sigma_z", "sigma_level"]
    assert {r["sigma_level"] for r in anchors} == {"1-sigma"}
    assert {r["id"] for r in anchors} == {f"A{k}" for k in range(1, 9)}
    yaml = (out / "anchors.yaml").read_text().splitlines()
    numbered = [line.split(":", 1)[0] for line in yaml if "{x: " in line]
    assert numbered == [str(k) for k in range(8)]  # LPS anchor numbers 0-255
    mapping = _rows(out / "anchors_lps_ids.csv")
    assert [(r["lps_id"], r["label"]) for r in mapping] == [(str(k), f"A{k + 1}") for k in range(8)]
    # the numbers carry the labelled anchors' positions
    pos = {d["id"]: d["position"] for d in doc["devices"]}
    first = yaml[[k for k, line in enumerate(yaml) if line.startswith("0:")][0]]
    assert f"x: {pos['A1'][0]:.4f}" in first
    heat = _rows(out / "heatmap.csv")
    assert set(heat[0]) == {"x", "y", "sigma3_m"} and len(heat) > 1000
    assert (out / "heatmap.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # stderr ends by saying where the results went
    assert f"results in {out}" in run["proc"].stderr
    assert "calibration.db" in run["proc"].stderr


def test_free_anchors_lie_within_their_3_sigma_ellipsoids(run):
    """A5..A8 are surveyed by height only: x and y come from the ranges alone.

    Bounds: the true position inside the predicted 3-sigma ellipsoid (Mahalanobis^2 below the
    chi^2(3) 99.73 % quantile), and within 3 cm horizontally (the predicted 3-sigma there is
    about 2 cm: 3 cm leaves room for the covariance itself being estimated).
    """
    site = run["site"]
    free = 0
    for d in run["result"]["devices"]:
        if d["role"] != "anchor":
            continue
        truth = np.array(site.device(d["id"]).position_m)
        err = np.array(d["position"]) - truth
        cov = np.array(d["covariance"])
        m2 = float(err @ np.linalg.solve(cov, err))
        assert m2 < CHI2_3_3SIGMA, (d["id"], err, np.sqrt(np.diag(cov)))
        assert math.hypot(err[0], err[1]) < 0.03, (d["id"], err)
        free += d["id"] in ("A5", "A6", "A7", "A8")
    assert free == 4


def test_tag_stops_are_found_where_the_tag_stood(run):
    path = run["site"].tag_path
    stops = [d for d in run["result"]["devices"] if d["role"] == "tag"]
    assert len(stops) == len(path)
    for d in stops:
        k = int(d["id"].split("@")[1]) - 1
        err = np.array(d["position"]) - np.array(path[k])
        assert math.hypot(err[0], err[1]) < 0.05 and abs(err[2]) < 0.1, (d["id"], err)


def test_the_nlos_links_are_the_outliers(run):
    found = {frozenset((o["from"], o["to"])) for o in run["result"]["outliers"]}
    declared = {frozenset((n.a, n.b)) for n in run["site"].nlos}
    assert declared <= found
    assert len(found) <= len(declared) + 1  # at most one false rejection


def test_hardware_delays_agree_with_the_site(run):
    """Recovered X = declared X + a4 / c: the delays absorb the shipped bias shift a4 of eq. 8
    (docs/device-calibration.md), which the simulator applies to every range.

    Bound: 3 standard deviations of the estimate plus 0.02 ns (the laser's 1.5 mm and the
    bias shape at the pairs' level, 3 mm together, are 0.01 ns of delay each).
    """
    site = run["site"]
    shift_ns = default_bias(5, 64).a4 / SPEED_OF_LIGHT_AIR_M_S * 1e9
    rows = {r["device"]: r for r in _rows(run["out"] / "device_calibration.csv")}
    assert set(rows) == {d.id for d in site.devices if d.role in ("anchor", "tag")}
    for dev, r in rows.items():
        assert r["source"] == "measured"
        expected = site.device(dev).hw_delay_ns + shift_ns
        got, std = float(r["delay_ns"]), float(r["std_ns"])
        assert 0 < std < 0.1
        assert abs(got - expected) < 3 * std + 0.02, (dev, got, expected, std)


def test_clock_offsets_relative_to_the_first_anchor(run):
    site = run["site"]
    ref = site.device("A1").clock_ppm
    rows = {r["device"]: r for r in _rows(run["out"] / "device_calibration.csv")}
    for dev, r in rows.items():
        if dev == "A1":
            continue
        assert r["clock_kind"] == "relative"
        # 0.05 ppm: the simulator's slow drift is 0.02 ppm
        assert float(r["clock_ppm"]) == pytest.approx(site.device(dev).clock_ppm - ref, abs=0.05)


def test_database_lists_every_usb_device_with_its_coefficients(run):
    proc = run_uwbc("devices", "--db", run["db"], "--csv")
    assert proc.returncode == 0, proc.stderr
    rows = {r["id"]: r for r in csv.DictReader(proc.stdout.splitlines())}
    site = run["site"]
    assert set(rows) == {d.id for d in site.usb_devices}
    for d in site.usb_devices:
        r = rows[d.id]
        assert r["eui"] == d.eui64 and r["role"] == d.role
        if d.role in ("anchor", "tag"):
            assert r["hw_delay_ns"] and r["hw_delay_std_ns"] and r["a4_m"] == "0"
            assert r["calibrated_at"] and r["site"] == site.name
            if d.id != "A1":
                assert r["clock_kind"] == "relative" and r["clock_reference"] == "A1"
    delays = {r["device"]: float(r["delay_ns"]) for r in _rows(run["out"] / "device_calibration.csv")}
    for dev, x in delays.items():
        assert float(rows[dev]["hw_delay_ns"]) == pytest.approx(x, abs=1e-4)


def test_known_devices_skip_calibration_and_the_quality_check_fails_after_writing(run, tmp_path):
    """A second commissioning with the same database: every device is known for this
    configuration, so no pair is recorded (and it says so); --max-sigma3 below what the
    site can reach exits 1 with the files written."""
    out = tmp_path / "again"
    db = copy_db(run["db"], tmp_path / "calibration.db")  # the shared run's database stays as it was
    proc = run_uwbc("commission", "--simulate", DEMO_SITE, "--survey", DEMO_SURVEY, "-o", out,
                    "--db", db, *FAST, "--stops", "1-4", "--max-sigma3", "0.001",
                    timeout=240)
    assert proc.returncode == 1, proc.stderr[-2000:]
    assert "not calibrated again" in proc.stderr
    assert "hardware delays in force" in proc.stderr
    assert " laser " not in proc.stderr and "pair 1 of" not in proc.stderr  # no pair recorded
    assert "--max-sigma3" in proc.stderr.strip().splitlines()[-1]
    rows = _rows(out / "device_calibration.csv")
    assert rows and all(r["source"] == "database" for r in rows)
    assert (out / "result.json").exists() and (out / "heatmap.png").exists()
    # no pair measured: pairs.csv says so (header only) and so does the run
    assert (out / "pairs.csv").read_text().strip() == "a,b,measured_m,true_m,rssi_dbm"
    assert "no hardware-delay pairs were measured" in proc.stderr


def _one_line_exit_2(proc):
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr
    return lines[0]


def test_survey_with_an_unknown_id_is_exit_2(tmp_path):
    survey = tmp_path / "survey.csv"
    survey.write_text(DEMO_SURVEY.read_text().replace("A3,", "A33,"))
    line = _one_line_exit_2(run_uwbc("commission", "--simulate", DEMO_SITE, "--survey", survey,
                                     "-o", tmp_path / "o", "--db", tmp_path / "db.sqlite"))
    assert str(survey) in line and "row 3 (line 4), column 'id'" in line and "'A33'" in line
    assert not (tmp_path / "db.sqlite").exists()  # nothing started, nothing created


def test_missing_survey_file_is_exit_2(tmp_path):
    line = _one_line_exit_2(run_uwbc("commission", "--simulate", DEMO_SITE, "--survey",
                                     tmp_path / "none.csv", "-o", tmp_path / "o"))
    assert "none.csv" in line


def test_site_file_with_an_error_is_exit_2(tmp_path):
    site = json.loads(DEMO_SITE.read_text())
    site["devices"][2]["position"] = [19.5, "far", 2.5]
    bad = tmp_path / "site.json"
    bad.write_text(json.dumps(site))
    line = _one_line_exit_2(run_uwbc("commission", "--simulate", bad, "--survey", DEMO_SURVEY,
                                     "-o", tmp_path / "o"))
    assert "device A3.position[1]" in line and str(bad) in line
    assert not (tmp_path / "o").exists()


def test_survey_text_in_a_coordinate_is_exit_2(tmp_path):
    survey = tmp_path / "survey.csv"
    survey.write_text(DEMO_SURVEY.read_text().replace("19.6,", "19.6m?,"))
    line = _one_line_exit_2(run_uwbc("commission", "--simulate", DEMO_SITE, "--survey", survey,
                                     "-o", tmp_path / "o"))
    assert "column 'x'" in line
