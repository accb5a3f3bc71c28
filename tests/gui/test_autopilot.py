"""``uwbc wizard --simulate demo.json --autopilot --screenshots DIR``: every page, one picture
each, and the exports, from the real command."""

from __future__ import annotations

import csv
import json

import numpy as np
from PySide6.QtGui import QImage

from app.core.site.flow import PageId
from app.core.site.layout import load_site
from app.resources import DEMO_SITE
from tests.helpers import run_uwbc


def _colours(path) -> int:
    img = QImage(str(path)).convertToFormat(QImage.Format.Format_RGB32)
    arr = np.frombuffer(img.constBits(), dtype=np.uint32, count=img.width() * img.height())
    return int(np.unique(arr[::7]).size)


def test_autopilot_walks_every_page_and_exports(qapp, tmp_path):
    shots = tmp_path / "shots"
    proc = run_uwbc("wizard", "--simulate", DEMO_SITE, "--autopilot", "--screenshots", shots,
                    "--db", tmp_path / "db.sqlite", "--speed", "2", "--stop-seconds", "1.5",
                    timeout=280, env={"QT_QPA_PLATFORM": "offscreen"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    pictures = sorted(shots.glob("*.png"))
    pages = [p for p in pictures if p.name[:2].isdigit()]
    assert [p.name for p in pages] == [f"{int(pid):02d}-{pid.name.lower()}.png" for pid in PageId]
    for p in pages:
        img = QImage(str(p))
        assert img.width() >= 1000 and img.height() >= 700, p.name
        assert _colours(p) > 20, f"{p.name} looks empty"
    # the heatmap page shows a colour map, not only widgets
    assert _colours(shots / "05-uncertainty.png") > 200
    for name in ("anchors.csv", "anchors.json", "anchors.yaml", "heatmap.csv", "heatmap.png",
                 "result.json"):
        assert (shots / name).stat().st_size > 0, name
    site = load_site(DEMO_SITE)
    with (shots / "anchors.csv").open() as fh:
        rows = {r["id"]: r for r in csv.DictReader(fh)}
    assert set(rows) == {d.id for d in site.devices if d.role == "anchor"}
    for dev, r in rows.items():
        truth = np.array(site.device(dev).position_m)
        got = np.array([float(r[k]) for k in "xyz"])
        assert np.hypot(*(got - truth)[:2]) < 0.05, dev
    doc = json.loads((shots / "result.json").read_text())
    assert {frozenset((o["from"], o["to"])) for o in doc["outliers"]} >= {
        frozenset((n.a, n.b)) for n in site.nlos}
    assert "page pictures" in proc.stderr
