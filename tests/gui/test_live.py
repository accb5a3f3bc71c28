"""The wizard on a small simulated hall, page by page, over the real serial stack.

One wizard for the module (the steps build on each other, in file order): identification,
calibration, tag stops, the survey, the live heatmap that updates as ranges arrive, a pulled
cable shown and recovered, the export, and closing with nothing left running.
"""

from __future__ import annotations

import threading

import numpy as np
import pytest

from app.core.site.flow import PageId
from app.core.site.layout import load_site
from tests.gui.conftest import go_to, small_site

WAIT_MS = 90_000


@pytest.fixture(scope="module")
def live(qapp, tmp_path_factory):
    from app.gui.app import build_wizard, make_app

    make_app()
    tmp = tmp_path_factory.mktemp("live")
    site = small_site(tmp / "small.json")
    w = build_wizard(site, str(tmp / "db.sqlite"), speed=2.0, stop_seconds=1.5)
    w.ask_before_closing = False
    w.show()
    yield {"wizard": w, "site": load_site(site), "tmp": tmp}
    w.shutdown()
    w.deleteLater()


def _go(w, qtbot, pid):
    return go_to(w, qtbot, pid, WAIT_MS)


def test_every_usb_device_is_identified(live, qtbot):
    w = live["wizard"]
    page = _go(w, qtbot, PageId.CONNECT)
    qtbot.waitUntil(page.isComplete, timeout=WAIT_MS)
    ids = [page.table.item(r, 0).text() for r in range(page.table.rowCount())]
    assert ids == [d.id for d in live["site"].devices]
    euis = {page.table.item(r, 0).text(): page.table.item(r, 2).text() for r in range(len(ids))}
    assert euis == {d.id: d.eui64 for d in live["site"].devices}


def test_calibration_pairs_give_every_device_a_delay(live, qtbot):
    w = live["wizard"]
    page = _go(w, qtbot, PageId.DEVICE_CAL)
    assert page.pairs and not page.isComplete()
    page.run_all()
    qtbot.waitUntil(page.isComplete, timeout=WAIT_MS)
    cals = w.ctx.session.calibrations
    assert {c.source for c in cals.values()} == {"measured"}
    for dev, c in cals.items():  # within 0.15 ns of the site's value (which absorbs a4/c)
        assert abs(c.delay_ns - (live["site"].device(dev).hw_delay_ns - 0.06)) < 0.15, dev


def test_topology_from_the_tag_stops(live, qtbot):
    w = live["wizard"]
    page = _go(w, qtbot, PageId.TOPOLOGY)
    assert not page.isComplete()
    page.run_all()
    qtbot.waitUntil(page.isComplete, timeout=WAIT_MS)
    assert len(w.ctx.session.stops) == len(live["site"].tag_path)
    assert page.plan.redraws >= 1 and len(page.plan.anchor_ids) == 5


def test_survey_entered(live, qtbot):
    w = live["wizard"]
    page = _go(w, qtbot, PageId.SURVEY)
    assert not page.isComplete()
    page.autopilot()
    assert page.isComplete(), page.verdict.text()


def test_live_heatmap_updates_when_new_ranges_arrive(live, qtbot):
    w = live["wizard"]
    page = _go(w, qtbot, PageId.UNCERTAINTY)
    view = page.heatmap
    qtbot.waitUntil(lambda: view.redraws >= 1, timeout=WAIT_MS)
    first = w.ctx.aligned
    batches0 = w.ctx.batches
    # the devices keep ranging: enough new exchanges start a new solve, which is drawn
    qtbot.waitUntil(lambda: w.ctx.aligned is not first and view.updates >= 2 and view.redraws >= 2,
                    timeout=WAIT_MS)
    second = w.ctx.aligned
    assert second.rows > first.rows
    assert view.map is second.map
    assert not np.array_equal(np.nan_to_num(first.map.sigma3_m), np.nan_to_num(second.map.sigma3_m))
    # drawn from the timer when a new map came, not once per batch of exchanges
    assert w.ctx.batches - batches0 > 10 * view.redraws
    assert view.redraws <= view.updates
    assert page.isComplete()


def test_a_pulled_cable_is_shown_and_recovered(live, qtbot):
    w = live["wizard"]
    page = w.currentPage()
    sim = w.ctx.sim
    sim.unplug("A2", seconds=None)
    qtbot.waitUntil(lambda: page.banner.isVisible() and "A2" in page.banner.text(), timeout=WAIT_MS)
    assert not w.ctx.session.device("A2").connected
    ex = w.ctx.collector.snapshot()
    a2 = ex.ids.index("A2")
    before = int(np.count_nonzero(ex.b == a2))
    sim.plug("A2")
    qtbot.waitUntil(lambda: not page.banner.isVisible(), timeout=WAIT_MS)
    assert w.ctx.session.device("A2").connected

    def more_from_a2() -> bool:
        e = w.ctx.collector.snapshot()
        return int(np.count_nonzero(e.b == a2)) > before + 50

    qtbot.waitUntil(more_from_a2, timeout=WAIT_MS)


def test_the_tag_on_verification_points(live, qtbot):
    from app.gui.verify_page import autopilot_points

    w = live["wizard"]
    page = _go(w, qtbot, PageId.VERIFY)
    assert not page.isComplete()  # points measured, or the decision to go on without
    page.autopilot()
    qtbot.waitUntil(lambda: w.ctx.verification is not None, timeout=WAIT_MS)
    points = autopilot_points(live["site"])
    checks = w.ctx.verification
    assert [c.id for c in checks] == list(points.ids)
    for c, truth in zip(checks, points.xyz_m):
        err = np.array(c.measured_m) - truth  # against where the simulator put the tag
        assert c.error_h_m == pytest.approx(float(np.hypot(*err[:2])), abs=1e-9)
    assert sum(c.passed for c in checks) >= 0.9 * len(checks), [
        (c.id, c.error_h_m, c.sigma3_h_m) for c in checks]
    qtbot.waitUntil(page.isComplete, timeout=WAIT_MS)


def test_export_writes_the_files_and_the_database(live, qtbot):
    w = live["wizard"]
    page = _go(w, qtbot, PageId.EXPORT)
    out = live["tmp"] / "export"
    page.folder.setText(str(out))
    page.to_devices.setChecked(True)
    acks = []
    w.ctx.hub.command_finished.connect(lambda dev, what, ok, msg: acks.append((dev, what, ok)))
    page.export()  # in the background: the window stays responsive
    assert not page.isComplete()
    qtbot.waitUntil(page.isComplete, timeout=WAIT_MS)
    measured = {d for d, c in w.ctx.session.calibrations.items() if c.source == "measured"}
    qtbot.waitUntil(lambda: {d for d, what, ok in acks if what == "write calibration" and ok}
                    == measured, timeout=WAIT_MS)
    for name in ("anchors.csv", "anchors.json", "anchors.yaml", "heatmap.csv", "heatmap.png",
                 "result.json", "verification.csv", "report.pdf"):
        assert (out / name).stat().st_size > 0
    assert (out / "report.pdf").read_bytes()[:5] == b"%PDF-"
    assert w.ctx.store.latest_commissioning(live["site"].name) is not None


def test_closing_leaves_nothing_running(live, qtbot):
    w = live["wizard"]
    threads = w.ctx.threads()
    assert threads  # the link workers were running
    sim = w.ctx.sim
    ports = list(sim.ports.values())
    w.close()
    qtbot.waitUntil(lambda: not any(t.isRunning() for t in threads), timeout=WAIT_MS)
    assert not sim.running and sim.control is None
    assert not any(__import__("os").path.exists(p) for p in ports)
    names = [t.name for t in threading.enumerate()]
    assert not [n for n in names if n.startswith("reader ")], names
    for page in w.pages.values():
        assert not page.timer.isActive()
    assert not w.page_of(PageId.UNCERTAINTY).heatmap.timer.isActive()
