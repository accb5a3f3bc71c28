"""Hot-plug on the connect page: new ports appear within 2 s, a failed port is tried again."""

from __future__ import annotations

from app.core.site.flow import PageId
from app.link.discovery import Candidate
from app.link.portwatch import PortWatcher


def test_ports_plugged_in_after_the_page_opened_appear_and_failed_ones_are_retried(wizard, qtbot, monkeypatch):
    page = wizard.page_of(PageId.CONNECT)
    bus: list[Candidate] = []
    page.watcher = PortWatcher(scan=lambda: list(bus), retry_s=60.0)
    calls: list[list[str]] = []
    monkeypatch.setattr(wizard.ctx, "connect_ports", lambda ports: calls.append(list(ports)))
    page.initializePage()
    page._asked = True  # the technician pressed Connect
    assert page._watch_timer.isActive()
    board = Candidate("/dev/ttyACM7", "USB 1366:0105 SEGGER J-Link (DWM1001)")
    bus.append(board)
    qtbot.waitUntil(lambda: "/dev/ttyACM7" in page.ports_label.text(), timeout=2000)
    qtbot.waitUntil(lambda: calls == [["/dev/ttyACM7"]], timeout=2000)
    # it did not answer; the technician replugs it: found again at once, not after 60 s
    wizard.ctx.failed_ports["/dev/ttyACM7"] = "/dev/ttyACM7: no answer to 'get info' after 6 attempts"
    qtbot.wait(700)
    assert calls == [["/dev/ttyACM7"]]  # not retried while it stays failed
    bus.clear()
    qtbot.waitUntil(lambda: "no UWB board found" in page.ports_label.text(), timeout=2000)
    bus.append(board)
    qtbot.waitUntil(lambda: len(calls) == 2, timeout=2000)
    assert calls[1] == ["/dev/ttyACM7"] and "/dev/ttyACM7" not in wizard.ctx.failed_ports


def test_rescan_button_polls_at_once(wizard, qtbot, monkeypatch):
    page = wizard.page_of(PageId.CONNECT)
    bus: list[Candidate] = []
    page.watcher = PortWatcher(scan=lambda: list(bus))
    monkeypatch.setattr(wizard.ctx, "connect_ports", lambda ports: None)
    page.initializePage()
    page._watch_timer.stop()
    bus.append(Candidate("/dev/ttyUSB3", "USB 0483:5740 STM virtual COM (EVB1000, TREK1000)"))
    page.rescan_button.click()
    assert "/dev/ttyUSB3" in page.ports_label.text()
    assert page.candidates == ["/dev/ttyUSB3"]
