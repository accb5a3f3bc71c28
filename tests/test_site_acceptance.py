"""A commissioned site as the customer gets it, end to end on the demo site.

Verification points (the tag put on tape-measured points), report.pdf (rasterised with
pdftoppm, text with pdftotext) and the revisit (``uwbc check``). Truth: the site file's
positions; the points are where the simulator puts the tag.
"""

from __future__ import annotations

import csv
import json
import re
import shutil
import subprocess

import numpy as np
import pytest

from app.core.site.layout import load_site, site_to_json
from app.resources import DEMO_SITE, DEMO_SURVEY
from tests.helpers import DEMO_FAST, DEMO_POINTS, copy_db, run_uwbc, write_points

FAST = DEMO_FAST
POINTS = DEMO_POINTS


def _rows(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _points(path):
    return write_points(path, POINTS)


@pytest.fixture(scope="module")
def site(demo_commission, tmp_path_factory):
    """The shared demo run (tests/conftest.py: demo_commission: the survey, the verification
    points POINTS, a technician), with this module's own copy of its database (the later
    commissioning and the revisits write into it)."""
    tmp = tmp_path_factory.mktemp("accepted")
    db = copy_db(demo_commission["db"], tmp / "db.sqlite")
    return {"tmp": tmp, "out": demo_commission["out"], "db": db, "proc": demo_commission["proc"],
            "site": load_site(DEMO_SITE)}


def test_verification_points_lie_within_their_predicted_3_sigma(site):
    rows = _rows(site["out"] / "verification.csv")
    assert [r["id"] for r in rows] == [p[0] for p in POINTS]
    for r, p in zip(rows, POINTS):
        if not r["measured_x"]:
            assert r["pass"] == "fail"  # not located: never a pass
            continue
        measured = np.array([float(r[k]) for k in ("measured_x", "measured_y", "measured_z")])
        err = measured - np.array(p[1:])
        # the file's errors are the measured position against the tape (the simulator's truth)
        assert float(r["error_h_m"]) == pytest.approx(np.hypot(*err[:2]), abs=2e-4)
        assert float(r["error_3d_m"]) == pytest.approx(np.linalg.norm(err), abs=2e-4)
        assert r["pass"] == ("pass" if float(r["error_h_m"]) <= float(r["sigma3_h_m"]) else "fail")
    inside = sum(r["pass"] == "pass" for r in rows)
    assert inside >= 0.9 * len(rows)
    # the prediction is not vacuous: a few centimetres, like the map
    assert all(0.005 < float(r["sigma3_h_m"]) < 0.1 for r in rows)


def test_report_renders_to_one_to_three_pages_with_every_section(site, tmp_path):
    pdf = site["out"] / "report.pdf"
    assert pdf.read_bytes()[:5] == b"%PDF-"
    pdftoppm, pdftotext = shutil.which("pdftoppm"), shutil.which("pdftotext")
    if pdftoppm is None or pdftotext is None:
        pytest.skip("poppler-utils not installed (packaging/system-deps.sh installs it)")
    subprocess.run([pdftoppm, "-r", "40", "-png", str(pdf), str(tmp_path / "page")], check=True)
    pages = sorted(tmp_path.glob("page-*.png"))
    assert 1 <= len(pages) <= 3
    from PySide6.QtGui import QImage

    for p in pages:
        img = QImage(str(p))
        assert not img.isNull() and img.width() > 200
        # not blank: dark text pixels on a white page
        dark = sum(img.pixelColor(x, y).lightness() < 100
                   for x in range(0, img.width(), 4) for y in range(0, img.height(), 4))
        assert dark > 10
    text = subprocess.run([pdftotext, "-layout", str(pdf), "-"], capture_output=True, text=True,
                          check=True).stdout
    text = text.replace("\ufb01", "fi").replace("\ufb00", "ff").replace("\ufb02", "fl")  # ligatures
    for section in ("Verdict", "ACCEPTED: the site is commissioned", "Devices and their calibration",
                    "Anchor positions", "Localization uncertainty map", "Rejected ranges",
                    "Verification points", "Warnings", "Demo hall", "R. Installer"):
        assert section in text, section
    assert "NOT ACCEPTED" not in text
    for d in site["site"].devices:
        assert d.eui64 in text  # every device with its calibration
    assert "A1 – A3" in text or "A3 – A1" in text  # the NLOS link rejected


def test_a_survey_off_by_30_cm_fails_and_so_do_the_points_near_that_anchor(site, tmp_path):
    with open(DEMO_SURVEY, newline="") as fh:
        rows = list(csv.reader(fh))
    a2 = next(r for r in rows if r[0] == "A2")
    a2[1], a2[2] = f"{float(a2[1]) + 0.212:.3f}", f"{float(a2[2]) + 0.212:.3f}"  # 0.30 m off
    survey = tmp_path / "survey.csv"
    with open(survey, "w", newline="") as fh:
        csv.writer(fh).writerows(rows)
    out = tmp_path / "out"
    proc = run_uwbc("commission", "--simulate", DEMO_SITE, "--survey", survey, "-o", out,
                    "--db", site["db"], "--verify", _points(tmp_path / "p.csv"), *FAST,
                    timeout=300)
    assert proc.returncode == 1, proc.stderr[-2000:]
    assert re.search(r"\(A2\) contradicts the ranges by 0\.[23]\d\d m", proc.stderr.strip().splitlines()[-1])
    rows = {r["id"]: r for r in _rows(out / "verification.csv")}
    truth = np.array(site["site"].device("A2").position_m[:2])
    near = sorted(POINTS, key=lambda p: np.hypot(p[1] - truth[0], p[2] - truth[1]))[:2]
    for p in near:
        assert rows[p[0]]["pass"] == "fail", rows[p[0]]
    text = subprocess.run(["pdftotext", str(out / "report.pdf"), "-"], capture_output=True,
                          text=True).stdout if shutil.which("pdftotext") else "NOT ACCEPTED"
    assert "NOT ACCEPTED" in text


def _site_file(path, seed, move=None):
    doc = site_to_json(load_site(DEMO_SITE))  # every drawn property written out
    doc["seed"] = seed  # another seed: other noise, the same devices
    if move is not None:
        dev, delta = move
        for d in doc["devices"]:
            if d["id"] == dev:
                d["position"] = [v + dv for v, dv in zip(d["position"], delta)]
    path.write_text(json.dumps(doc))
    return path


def test_revisit_names_the_moved_anchor_alone_and_locates_it_again(site, tmp_path):
    stored = json.loads((site["out"] / "result.json").read_text())
    before = {d["id"]: np.array(d["position"]) for d in stored["devices"] if d["role"] == "anchor"}
    moved_site = _site_file(tmp_path / "site.json", load_site(DEMO_SITE).seed, ("A6", (-0.4, 0.0, 0.0)))
    out = tmp_path / "check"
    proc = run_uwbc("check", "--simulate", moved_site, "--result", site["out"] / "result.json",
                    "-o", out, "--db", site["db"], "--speed", "2", timeout=240)
    assert proc.returncode == 1, proc.stderr[-2000:]
    doc = json.loads((out / "result.json").read_text())
    assert doc["moved"] == ["A6"]
    truth = load_site(moved_site)
    after = {d["id"]: np.array(d["position"]) for d in doc["devices"] if d["role"] == "anchor"}
    assert np.linalg.norm(after["A6"] - np.array(truth.device("A6").position_m)) < 0.1
    for a, p in after.items():
        if a != "A6":
            assert np.linalg.norm(p - np.array(truth.device(a).position_m)) < 0.03
            assert np.allclose(p, before[a])  # held: the world frame is kept
    assert "A6" in proc.stderr.strip().splitlines()[-1]
    assert re.search(r"A6 .* MOVED by 0\.(3[6-9]|4[0-4])\d m", proc.stderr)


def test_revisit_of_an_intact_site_exits_0(site, tmp_path):
    for seed in (11, 12, 13):
        out = tmp_path / f"check{seed}"
        proc = run_uwbc("check", "--simulate", _site_file(tmp_path / f"s{seed}.json", seed),
                        "--result", site["out"] / "result.json", "-o", out, "--db", site["db"],
                        "--speed", "2", timeout=240)
        assert proc.returncode == 0, proc.stderr[-2000:]
        assert json.loads((out / "result.json").read_text())["moved"] == []


def test_the_wizard_revisit_names_the_moved_anchor(site, tmp_path, qtbot):
    from app.gui.app import build_wizard, make_app
    from app.core.site.flow import PageId

    make_app()
    moved_site = _site_file(tmp_path / "site.json", 5, ("A3", (0.0, -0.4, 0.0)))
    w = build_wizard(str(moved_site), str(site["db"]), speed=2.0)
    qtbot.addWidget(w)
    try:
        panel = w.page_of(PageId.WELCOME).revisit
        panel.start(str(site["out"] / "result.json"), str(tmp_path / "revisit"))
        qtbot.waitUntil(lambda: panel.outcome is not None or "color:#b71c1c" in panel.report.text(),
                        timeout=180000)
        assert panel.outcome is not None, panel.report.text()
        assert panel.outcome.moved == ["A3"]
        assert "Moved: A3" in panel.report.text()
        doc = json.loads((tmp_path / "revisit" / "result.json").read_text())
        assert doc["moved"] == ["A3"]
    finally:
        w.shutdown()
