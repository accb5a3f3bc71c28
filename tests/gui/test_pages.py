"""Each page's completeness follows the flow's rules, and the survey table checks every cell."""

from __future__ import annotations

from dataclasses import replace

from PySide6.QtGui import QColor

from app.core.site.acceptance import Acceptance
from app.core.site.flow import MIN_RANGES_PER_LINK, DeviceCal, PageId, ResultStatus, StopStatus
from app.workflow.survey import COLUMNS
from tests.gui.conftest import devices


def _page(wizard, pid):
    page = wizard.page_of(pid)
    page.tick()
    return page


def test_connect_page_is_incomplete_without_devices_and_with_mixed_configurations(wizard):
    s = wizard.ctx.session
    page = _page(wizard, PageId.CONNECT)
    assert not page.isComplete()
    assert "no device is connected" in page.verdict.text()
    s.devices = devices()
    page.tick()
    assert page.isComplete()
    s.devices = tuple(replace(d, uwb_config="ch2-prf16-p128-6800kbps") if d.id == "A3" else d
                      for d in s.devices)
    page.tick()
    assert not page.isComplete()
    assert "mixed UWB configurations" in page.verdict.text() and "A3" in page.verdict.text()


def test_connect_page_waits_for_every_port_asked(wizard):
    wizard.ctx.session.devices = devices()
    wizard.ctx.asked_ports = {"/dev/ttyACM0", "/dev/ttyUSB7"}
    page = _page(wizard, PageId.CONNECT)
    assert not page.isComplete()  # a port has neither answered nor failed yet


def test_device_calibration_page_needs_delays_or_the_decision_to_go_on(wizard):
    s = wizard.ctx.session
    s.devices = devices()
    page = _page(wizard, PageId.DEVICE_CAL)
    assert not page.isComplete()
    page.uncalibrated.setChecked(True)
    page.tick()
    assert page.isComplete() and s.accept_uncalibrated
    page.uncalibrated.setChecked(False)
    s.calibrations = {d.id: DeviceCal(d.id, 0.1, 0.02, "measured") for d in s.devices}
    page.tick()
    assert page.isComplete()


def test_topology_page_needs_enough_stops(wizard):
    s = wizard.ctx.session
    s.devices = devices()
    anchors = [d.id for d in s.anchors]
    s.anchor_links = {a: tuple(b for b in anchors if b != a) for a in anchors}
    page = wizard.page_of(PageId.TOPOLOGY)
    page.refresh = lambda: None  # the rule alone, without recorded data
    s.stops = {f"T1@{k}": StopStatus(f"T1@{k}", k, tuple((a, MIN_RANGES_PER_LINK) for a in anchors))
               for k in range(1, 3)}
    page.tick()
    assert not page.isComplete() and "2 of at least 4 tag stops" in page.verdict.text()
    for k in range(3, 5):
        s.stops[f"T1@{k}"] = StopStatus(f"T1@{k}", k, tuple((a, MIN_RANGES_PER_LINK) for a in anchors))
    page.tick()
    assert page.isComplete()
    page.busy = True  # a stop being recorded or a solve running
    page.tick()
    assert not page.isComplete()


def test_uncertainty_page_needs_an_aligned_result(wizard):
    s = wizard.ctx.session
    page = wizard.page_of(PageId.UNCERTAINTY)
    page.tick()
    assert not page.isComplete()
    s.result = ResultStatus(True, "ok", True, anchors=5, worst_sigma3_m=0.1)
    page.tick()
    assert not page.isComplete()  # the survey is not yet judged against the ranges
    s.acceptance = Acceptance(True)
    page.tick()
    assert page.isComplete()


def _survey(wizard):
    s = wizard.ctx.session
    s.devices = devices()
    page = wizard.page_of(PageId.SURVEY)
    page.fill([["A1", "0", "0", "2.5"], ["A2", "12", "0", "2.9"], ["A3", "12", "9.5", "2.4"],
               ["A4", "0.2", "9.6", "3.1"], ["A5", "", "", "2.8"]])
    assert page.isComplete(), page.verdict.text()
    return page


def _is_red(page, row, col):
    return page.table.item(row, col).background().color() == QColor("#ffcdd2")


def test_survey_table_rejects_text(wizard):
    page = _survey(wizard)
    page.set_cell(1, COLUMNS.index("x"), "twelve")
    assert not page.isComplete()
    assert _is_red(page, 1, 1)
    assert "'twelve' is not a number" in page.table.item(1, 1).toolTip()
    assert "row 2, column 'x'" in page.verdict.text()
    page.set_cell(1, 1, "12,0")  # a decimal comma is accepted
    assert page.isComplete() and not _is_red(page, 1, 1)


def test_survey_table_rejects_impossible_coordinates_and_other_units(wizard):
    page = _survey(wizard)
    page.set_cell(2, COLUMNS.index("y"), "9500")  # millimetres typed
    assert not page.isComplete() and "not a possible coordinate" in page.table.item(2, 2).toolTip()
    page.set_cell(2, 2, "950 cm")
    assert "type metres" in page.table.item(2, 2).toolTip()
    page.set_cell(2, 2, "9.5 m")
    assert page.isComplete()
    page.set_cell(0, COLUMNS.index("z"), "-500")
    assert not page.isComplete() and "mounting height" in page.table.item(0, 3).toolTip()


def test_survey_table_rejects_unknown_and_duplicate_ids(wizard):
    page = _survey(wizard)
    page.set_cell(4, 0, "A9")
    assert not page.isComplete() and "not an anchor of this site" in page.table.item(4, 0).toolTip()
    page.set_cell(4, 0, "A1")
    assert not page.isComplete() and "already surveyed in row 1" in page.table.item(4, 0).toolTip()
    page.set_cell(4, 0, "A5")
    assert page.isComplete()


def test_survey_table_needs_four_full_anchors_not_on_one_line(wizard):
    page = _survey(wizard)
    assert page.ctx.session.survey.height_only == ("A5",)
    page.set_cell(3, 1, "")
    page.set_cell(3, 2, "")  # A4 becomes height-only
    assert not page.isComplete() and "3 anchor(s) with x, y and z" in page.verdict.text()
    page.fill([["A1", "0", "0", "2.5"], ["A2", "4", "0.1", "2.5"], ["A3", "8", "0.2", "2.6"],
               ["A4", "12", "0.1", "2.7"]])
    assert not page.isComplete() and "nearly on one line" in page.verdict.text()


def test_a_flat_survey_is_warned_about_but_allowed(wizard):
    page = _survey(wizard)
    page.fill([["A1", "0", "0", "2.5"], ["A2", "12", "0", "2.5"], ["A3", "12", "9.5", "2.5"],
               ["A4", "0.2", "9.6", "2.5"]])
    assert page.isComplete()
    assert "nearly in one plane" in page.verdict.text()


def test_survey_csv_is_loaded_into_the_table(wizard, tmp_path):
    page = _survey(wizard)
    csv = tmp_path / "s.csv"
    csv.write_text("id,x,y,z,std_m\nA1,0,0,2.5,0.01\nA2,12,0,2.9,\nA3,12,9.5,2.4,\nA4,0.2,9.6,3.1,\n")
    page.load(csv)
    assert [page.table.item(r, 0).text() for r in range(page.table.rowCount())] == ["A1", "A2", "A3", "A4"]
    assert page.isComplete()
    bad = tmp_path / "bad.csv"
    bad.write_text("id,x,y,z\nA1,zero,0,2\n")
    page.load(bad)
    assert not page.isComplete() and "bad.csv" in page.verdict.text()
