"""The commissioning's step rules, checked without Qt (app.core.site.flow)."""

from __future__ import annotations

import math

import pytest

from app.core.site.acceptance import Acceptance
from app.core.site.flow import (MIN_RANGES_PER_LINK, DeviceCal, DeviceStatus, Flow, PageId,
                           ResultStatus, Session, StopStatus, SurveyStatus, device_findings)

CFG = "ch5-prf64-p128-6800kbps"


def _dev(i, role="anchor", **kw):
    base = dict(id=i, role=role, eui64=f"DECA0000000000{len(i):01d}{ord(i[-1]):01X}",
                firmware="aura-1.5.0", uwb_config=CFG)
    base.update(kw)
    return DeviceStatus(**base)


def _hall(n_anchors=8, **kw) -> tuple[DeviceStatus, ...]:
    return tuple(_dev(f"A{k + 1}", eui64=f"DECA{k:012X}") for k in range(n_anchors)) + (
        _dev("T1", "tag", eui64="DECA0000000000FF", **kw),)


def _stop(k, anchors=8, n=MIN_RANGES_PER_LINK):
    return StopStatus(f"T1@{k + 1}", k, tuple((f"A{a + 1}", n) for a in range(anchors)))


def _ready_session() -> Session:
    s = Session(site="hall", devices=_hall())
    s.calibrations = {d.id: DeviceCal(d.id, 0.1, 0.02, "measured") for d in s.devices}
    s.stops = {st.id: st for st in (_stop(k) for k in range(5))}
    ids = [d.id for d in s.anchors]
    s.anchor_links = {a: tuple(b for b in ids if b != a) for a in ids}
    s.survey = SurveyStatus(full=("A1", "A2", "A3", "A4"))
    s.result = ResultStatus(True, "ok", True, anchors=8, worst_sigma3_m=0.08)
    s.acceptance = Acceptance(True)
    s.verification = tuple((f"P{k}", True) for k in range(10))
    s.exported = ("anchors.csv",)
    return s


def test_order_is_the_papers_procedure_and_ends():
    flow = Flow()
    pages = [PageId.WELCOME]
    while (nxt := flow.next_page(pages[-1])) is not None:
        pages.append(nxt)
    assert pages == [PageId.WELCOME, PageId.CONNECT, PageId.DEVICE_CAL, PageId.TOPOLOGY,
                     PageId.SURVEY, PageId.UNCERTAINTY, PageId.VERIFY, PageId.EXPORT]


def test_a_complete_session_passes_every_step():
    assert Flow().first_blocked(_ready_session()) is None


def test_cannot_go_on_without_connected_devices():
    v = Flow().check(PageId.CONNECT, Session())
    assert not v.ok and "no device is connected" in v.blockers[0]
    # radio-only devices alone do not count as connected
    v = device_findings(tuple(_dev(f"A{k}", usb=False) for k in range(5)))
    assert not v.ok


def test_mixed_uwb_configurations_block_and_name_the_odd_device():
    devs = list(_hall())
    devs[2] = _dev("A3", eui64="DECA00000000AAAA", uwb_config="ch2-prf16-p128-6800kbps")
    v = Flow().check(PageId.CONNECT, Session(devices=tuple(devs)))
    assert not v.ok
    text = " ".join(v.blockers)
    assert "mixed UWB configurations" in text and "A3 (ch2-prf16-p128-6800kbps)" in text
    assert CFG in text


def test_duplicate_ids_and_one_device_on_two_ports_block():
    devs = list(_hall())
    devs.append(_dev("A2", eui64="DECA0000000000EE"))
    v = Flow().check(PageId.CONNECT, Session(devices=tuple(devs)))
    assert not v.ok and any("A2 is used by more than one device" in b for b in v.blockers)
    devs = list(_hall())
    devs.append(_dev("A9", eui64=devs[0].eui64))
    v = Flow().check(PageId.CONNECT, Session(devices=tuple(devs)))
    assert not v.ok and any("answers on two ports" in b for b in v.blockers)


def test_too_few_anchors_block_and_a_missing_tag_warns():
    v = Flow().check(PageId.CONNECT, Session(devices=_hall(3)))
    assert not v.ok and any("only 3 anchor(s)" in b for b in v.blockers)
    v = Flow().check(PageId.CONNECT, Session(devices=_hall()[:-1]))
    assert v.ok and any("no tag" in w for w in v.warnings)


def test_mixed_firmware_warns_but_does_not_block():
    devs = list(_hall())
    devs[0] = _dev("A1", eui64="DECA000000000000", firmware="aura-1.4.2")
    v = Flow().check(PageId.CONNECT, Session(devices=tuple(devs)))
    assert v.ok and any("firmware versions differ" in w and "A1" in w for w in v.warnings)


def test_a_lost_link_blocks_connecting_until_it_is_back():
    s = Session(devices=_hall())
    s.set_connected("A4", False)
    v = Flow().check(PageId.CONNECT, s)
    assert not v.ok and any("no link to A4" in b for b in v.blockers)
    s.set_connected("A4", True)
    assert Flow().check(PageId.CONNECT, s).ok


def test_device_calibration_needs_every_ranging_device_or_a_decision():
    s = _ready_session()
    del s.calibrations["A5"]
    s.calibrations["T1"] = DeviceCal("T1", 0.0, math.nan, "none")
    v = Flow().check(PageId.DEVICE_CAL, s)
    assert not v.ok and "A5, T1" in v.blockers[0]
    s.accept_uncalibrated = True
    v = Flow().check(PageId.DEVICE_CAL, s)
    assert v.ok and any("zero assumed" in w for w in v.warnings)


def test_listeners_and_radio_only_devices_need_no_hardware_delay():
    s = _ready_session()
    s.devices += (_dev("L1", "listener", eui64="DECA000000000L01".replace("L", "0")),
                  _dev("A9", usb=False, eui64=""))
    v = Flow().check(PageId.DEVICE_CAL, s)
    assert v.ok, v.blockers


def test_delays_from_the_database_are_said_so():
    s = _ready_session()
    s.calibrations["A2"] = DeviceCal("A2", 0.3, 0.02, "database")
    v = Flow().check(PageId.DEVICE_CAL, s)
    # information, not a warning: nothing to do about it
    assert v.ok and v.notes == ("A2: hardware delay from the calibration database (calibrated "
                                "before for this configuration)",)
    assert not any("calibration database" in w for w in v.warnings)


def test_topology_needs_enough_tag_stops_seen_by_enough_anchors():
    s = _ready_session()
    s.stops = {st.id: st for st in (_stop(k) for k in range(3))}
    v = Flow().check(PageId.TOPOLOGY, s)
    assert not v.ok and "3 of at least 4 tag stops" in v.blockers[0]
    # a stop seen by only 3 anchors, or with too few ranges, does not count
    s.stops["T1@4"] = _stop(3, anchors=3)
    s.stops["T1@5"] = _stop(4, n=MIN_RANGES_PER_LINK - 1)
    v = Flow().check(PageId.TOPOLOGY, s)
    assert not v.ok and any("T1@4" in w for w in v.warnings)
    s.stops["T1@6"] = _stop(5)
    assert Flow().check(PageId.TOPOLOGY, s).ok
    assert not Flow(min_tag_stops=5).check(PageId.TOPOLOGY, s).ok


def test_topology_needs_anchor_to_anchor_ranges():
    s = _ready_session()
    s.anchor_links["A7"] = ("A1", "A2")
    v = Flow().check(PageId.TOPOLOGY, s)
    assert not v.ok and any("anchor A7 has ranges to fewer than 3" in b for b in v.blockers)


def test_a_failed_topology_solve_blocks_with_its_message():
    s = _ready_session()
    s.topology = ResultStatus(False, "only 2 anchor(s) can be located", False)
    v = Flow().check(PageId.TOPOLOGY, s)
    assert not v.ok and "only 2 anchor(s) can be located" in v.blockers[-1]


def test_survey_needs_four_full_anchors_and_no_errors():
    s = _ready_session()
    s.survey = None
    assert not Flow().check(PageId.SURVEY, s).ok
    s.survey = SurveyStatus(full=("A1", "A2", "A3"), height_only=("A5", "A6"))
    v = Flow().check(PageId.SURVEY, s)
    assert not v.ok and "3 anchor(s) with x, y and z surveyed" in v.blockers[0]
    s.survey = SurveyStatus(full=("A1", "A2", "A3", "A4"), errors=("row 2, x: 'abc' is not a number",))
    v = Flow().check(PageId.SURVEY, s)
    assert not v.ok and "row 2, x" in v.blockers[0]
    s.survey = SurveyStatus(full=("A1", "A2", "A3", "A4"), warnings=("nearly in one plane",))
    v = Flow().check(PageId.SURVEY, s)
    assert v.ok and v.warnings == ("nearly in one plane",)


def test_uncertainty_needs_a_successful_aligned_solve():
    s = _ready_session()
    s.result = None
    assert not Flow().check(PageId.UNCERTAINTY, s).ok
    s.result = ResultStatus(False, "did not converge", True)
    assert "did not converge" in Flow().check(PageId.UNCERTAINTY, s).blockers[0]
    s.result = ResultStatus(True, "ok", False)
    assert not Flow().check(PageId.UNCERTAINTY, s).ok
    s.result = ResultStatus(True, "ok", True, outliers=2, worst_sigma3_m=0.2)
    v = Flow(max_sigma3_m=0.1).check(PageId.UNCERTAINTY, s)
    assert v.ok and any("2 range(s) rejected" in w for w in v.warnings)
    assert any("0.200 m, above the 0.100 m" in w for w in v.warnings)
    assert not any("above" in w for w in Flow(max_sigma3_m=0.3).check(PageId.UNCERTAINTY, s).warnings)


def test_a_survey_that_contradicts_the_ranges_blocks_the_uncertainty_step():
    s = _ready_session()
    s.acceptance = None
    v = Flow().check(PageId.UNCERTAINTY, s)
    assert not v.ok and "being checked" in v.blockers[0]
    s.acceptance = Acceptance(False, messages=("rows 1 (A1) and 3 (A3) look swapped",))
    v = Flow().check(PageId.UNCERTAINTY, s)
    assert not v.ok and "rows 1 (A1) and 3 (A3) look swapped" in v.blockers


def test_verification_needs_points_inside_their_3_sigma_or_a_decision():
    s = _ready_session()
    s.verification = None
    assert not Flow().check(PageId.VERIFY, s).ok
    s.skip_verification = True
    v = Flow().check(PageId.VERIFY, s)
    assert v.ok and "predicted, not measured" in v.warnings[0]
    s.verification = tuple((f"P{k}", k >= 2) for k in range(10))  # 8 of 10
    v = Flow().check(PageId.VERIFY, s)
    assert not v.ok and "P0, P1" in v.blockers[0] and "not accepted" in v.blockers[0]
    s.accept_failed_verification = True
    assert Flow().check(PageId.VERIFY, s).ok
    s.verification = tuple((f"P{k}", k >= 1) for k in range(10))  # 9 of 10
    s.accept_failed_verification = False
    v = Flow().check(PageId.VERIFY, s)
    assert v.ok and v.warnings == ("9 of 10 verification points within their predicted "
                                   "3-sigma; outside: P0",)
    # all inside: worth knowing, nothing to look at
    s.verification = tuple((f"P{k}", True) for k in range(10))
    v = Flow().check(PageId.VERIFY, s)
    assert v.ok and not v.warnings and v.notes == ("10 of 10 verification points within "
                                                   "their predicted 3-sigma",)


def test_export_is_done_when_something_was_exported():
    s = _ready_session()
    s.exported = ()
    assert Flow().first_blocked(s)[0] == PageId.EXPORT


#: What takes each step's completeness away from a complete session, and the words that say so.
_BREAK = {
    PageId.CONNECT: (lambda s: setattr(s, "devices", ()), "no device is connected"),
    PageId.DEVICE_CAL: (lambda s: s.calibrations.pop("A2"), "A2 has no hardware delay"),
    PageId.TOPOLOGY: (lambda s: setattr(s, "stops", {}), "0 of at least 4 tag stops"),
    PageId.SURVEY: (lambda s: setattr(s, "survey", None), "enter the surveyed positions"),
    PageId.UNCERTAINTY: (lambda s: setattr(s, "result", None), "no solve with the survey"),
    PageId.VERIFY: (lambda s: setattr(s, "verification", None), "verification"),
    PageId.EXPORT: (lambda s: setattr(s, "exported", ()), "nothing exported"),
}


@pytest.mark.parametrize("page", list(PageId))
def test_every_page_has_a_rule_that_can_block_it(page):
    s = _ready_session()
    v = Flow().check(page, s)
    assert v.ok and v.blockers == ()
    if page == PageId.WELCOME:
        return
    breaker, words = _BREAK[page]
    breaker(s)
    v = Flow().check(page, s)
    assert not v.ok and any(words in b for b in v.blockers), v.blockers
    assert Flow().first_blocked(s)[0] <= page
