"""The wizard on a small gateway site, off the happy path: the gateway's cable pulled during
the tag stops (every radio-only device falls silent at once), and Esc with work unsaved.

Five anchors and the tag are radio-only; a listener on USB overhears them (the gateway).
"""

from __future__ import annotations

import json

import pytest

from app.core.site.flow import PageId
from app.core.site.layout import load_site
from tests.gui.conftest import go_to

WAIT_MS = 120_000


def gateway_site(path) -> str:
    corners = [(0.3, 0.4, 2.6), (12.1, 0.5, 2.9), (12.0, 9.6, 2.5), (0.4, 9.5, 3.1), (6.1, 4.8, 2.8)]
    stops = [(3.0, 3.0, 1.1), (9.0, 2.5, 1.0), (9.5, 7.0, 1.2), (3.0, 7.5, 1.0), (6.0, 2.0, 0.9)]
    doc = {"name": "small gateway hall", "seed": 5,
           "uwb": {"channel": 5, "prf_mhz": 64, "preamble": 128, "data_rate_kbps": 6800},
           "range_noise_m": 0.03,
           "devices": [{"id": f"A{k + 1}", "role": "anchor", "position": list(p), "usb": False}
                       for k, p in enumerate(corners)]
           + [{"id": "T1", "role": "tag", "position": list(stops[0]), "usb": False},
              {"id": "GW", "role": "listener", "position": [6.0, 5.0, 2.2], "usb": True}],
           "tag_path": [list(p) for p in stops]}
    path.write_text(json.dumps(doc))
    return str(path)


@pytest.fixture(scope="module")
def gw(qapp, tmp_path_factory):
    from app.gui.app import build_wizard, make_app

    make_app()
    tmp = tmp_path_factory.mktemp("gwlive")
    site = gateway_site(tmp / "gw.json")
    w = build_wizard(site, str(tmp / "db.sqlite"), speed=2.0, stop_seconds=1.5)
    w.show()
    yield {"wizard": w, "site": load_site(site)}
    w.ask_before_closing = False
    w.shutdown()
    w.deleteLater()


def _go(w, qtbot, pid):
    return go_to(w, qtbot, pid, WAIT_MS)


def test_the_bench_and_the_pairs_of_radio_only_devices(gw, qtbot):
    w = gw["wizard"]
    page = _go(w, qtbot, PageId.CONNECT)
    qtbot.waitUntil(page.isComplete, timeout=WAIT_MS)
    assert w.ctx.gateways() == ["GW"], {k: (i.id, i.role) for k, i in w.ctx.identities.items()}
    page = _go(w, qtbot, PageId.DEVICE_CAL)
    page.run_all()
    qtbot.waitUntil(page.isComplete, timeout=WAIT_MS)
    assert set(w.ctx.session.calibrations) >= {"A1", "A2", "A3", "A4", "A5", "T1"}


def test_a_pulled_gateway_cable_names_the_gateway_and_loses_nothing(gw, qtbot):
    w = gw["wizard"]
    page = _go(w, qtbot, PageId.TOPOLOGY)
    page.run_all()
    qtbot.waitUntil(lambda: len(w.ctx.session.stops) >= 1, timeout=WAIT_MS)
    before = len(w.ctx.collector.snapshot())
    w.ctx.sim.unplug("GW", seconds=None)
    qtbot.waitUntil(lambda: page.banner.isVisible(), timeout=WAIT_MS)
    text = page.banner.text()
    assert "GW" in text and "gateway" in text and "6 radio-only devices" in text, text
    assert not page.isComplete()
    w.ctx.sim.plug("GW")
    qtbot.waitUntil(lambda: not page.banner.isVisible(), timeout=WAIT_MS)
    # every stop is recorded after all, and nothing recorded before the pull is gone
    qtbot.waitUntil(page.isComplete, timeout=WAIT_MS)
    assert len(w.ctx.session.stops) == len(gw["site"].tag_path)
    assert len(w.ctx.collector.snapshot()) > before
    assert w.ctx.topology is not None and w.ctx.topology.result.success


def test_esc_with_work_unsaved_asks_first(gw, qtbot, monkeypatch):
    from PySide6.QtCore import Qt
    from PySide6.QtWidgets import QMessageBox

    w = gw["wizard"]
    asked = []

    def answer(*args, **kwargs):
        asked.append(args[2] if len(args) > 2 else kwargs.get("text", ""))
        return QMessageBox.StandardButton.Cancel

    monkeypatch.setattr(QMessageBox, "question", answer)
    qtbot.keyClick(w, Qt.Key.Key_Escape)
    qtbot.wait(200)
    assert asked, "Esc closed the wizard without asking"
    assert w.isVisible() and w.currentId() == int(PageId.TOPOLOGY)
