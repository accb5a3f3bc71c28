"""GUI test set-up: a wizard over real ports (no simulator) for page rules, and helpers."""

from __future__ import annotations

import json

import pytest

from app.core.site.flow import DeviceStatus

CFG = "ch5-prf64-p128-6800kbps"


@pytest.fixture
def wizard(qtbot, tmp_path):
    """A wizard without a simulator (real-device mode), closed after the test."""
    from app.gui.app import build_wizard, make_app

    make_app()
    w = build_wizard(None, str(tmp_path / "db.sqlite"))
    w.ask_before_closing = False  # the tests close it with unsaved work
    qtbot.addWidget(w)
    yield w
    w.shutdown()


def devices(n_anchors: int = 5, **kw) -> tuple[DeviceStatus, ...]:
    out = tuple(DeviceStatus(id=f"A{k + 1}", role="anchor", eui64=f"DECA{k:012X}",
                             firmware="aura-1.5.0", uwb_config=CFG, port=f"/dev/ttyACM{k}")
                for k in range(n_anchors))
    return out + (DeviceStatus(id="T1", role="tag", eui64="DECA0000000000FF", firmware="aura-1.5.0",
                               uwb_config=CFG, port="/dev/ttyACM9", **kw),)


def small_site(path, *, anchors: int = 5, stops: int = 5, seed: int = 11) -> str:
    """A small simulated hall (all devices on USB) written to ``path``; returns the path."""
    corners = [(0.3, 0.4, 2.6), (12.1, 0.5, 2.9), (12.0, 9.6, 2.5), (0.4, 9.5, 3.1), (6.1, 4.8, 2.8),
               (6.0, 0.2, 2.7), (12.3, 4.9, 3.0), (0.2, 5.0, 2.4)][:anchors]
    path_pts = [(3.0, 3.0, 1.1), (9.0, 2.5, 1.0), (9.5, 7.0, 1.2), (3.0, 7.5, 1.0), (6.0, 2.0, 0.9),
                (7.5, 8.5, 1.3)][:stops]
    doc = {"name": "small hall", "seed": seed,
           "uwb": {"channel": 5, "prf_mhz": 64, "preamble": 128, "data_rate_kbps": 6800},
           "range_noise_m": 0.03,
           "devices": [{"id": f"A{k + 1}", "role": "anchor", "position": list(p), "usb": True}
                       for k, p in enumerate(corners)]
           + [{"id": "T1", "role": "tag", "position": list(path_pts[0]), "usb": True}],
           "tag_path": [list(p) for p in path_pts]}
    path.write_text(json.dumps(doc))
    return str(path)


def go_to(w, qtbot, pid, timeout_ms: int = 90_000):
    """Wait until the wizard's page is complete, press Next, and check that ``pid`` is shown."""
    qtbot.waitUntil(w.currentPage().isComplete, timeout=timeout_ms)
    w.next()
    assert w.currentId() == int(pid)
    return w.currentPage()
