"""Every page readable at 1366x768 and at the wizard's minimum size (1000x700), at 100 % and
125 % scaling: no clipped or elided text, no overlapping plot labels, legends off the data.

The pictures are saved in the test's tmp folder (``screens/SIZE-NN-page.png``). The checks
themselves are tested on widgets that are clipped on purpose, so they can fail.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pyqtgraph as pg
import pytest
from PySide6.QtWidgets import QCheckBox, QHBoxLayout, QLabel, QPushButton, QWidget

from app.core.site.flow import PageId
from tests.gui import screens
from tests.gui.readability import (plot_problems, sibling_problems, text_item_problems,
                                   widget_problems)
from tests.helpers import ROOT

SIZES = ((1366, 768), (1000, 700))


@pytest.fixture(scope="module")
def outcomes():
    return screens.hall_outcomes()


@pytest.fixture
def sim_wizard(qtbot, tmp_path):
    from tests.gui.conftest import small_site

    site = small_site(tmp_path / "hall.json", anchors=8, stops=6)
    w = screens.build(site, str(tmp_path / "db.sqlite"))
    qtbot.addWidget(w)
    yield w
    w.shutdown()


def test_the_minimum_size_is_at_most_1000_by_700(sim_wizard):
    hint = sim_wizard.minimumSize()
    assert 0 < hint.width() <= 1000 and 0 < hint.height() <= 700
    sim_wizard.resize(600, 400)  # smaller than allowed: the window stays at its minimum
    assert sim_wizard.width() >= hint.width() and sim_wizard.height() >= hint.height()


@pytest.mark.parametrize("size", SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
def test_every_page_is_readable(sim_wizard, outcomes, tmp_path, size):
    out = tmp_path / "screens"
    out.mkdir()
    problems = screens.render(sim_wizard, outcomes, size, out, f"{size[0]}x{size[1]}")
    assert list(problems) == [f"{int(p):02d}-{p.name.lower()}" for p in PageId]
    assert not {k: v for k, v in problems.items() if v}
    pictures = sorted(out.glob("*.png"))
    assert len(pictures) == len(PageId)
    assert all(p.stat().st_size > 10_000 for p in pictures)


def test_the_real_device_pages_are_readable_at_the_minimum_size(wizard, outcomes, tmp_path):
    """Without a simulator: the port field on the connect page, "Record this pair", ..."""
    problems = screens.render(wizard, outcomes, SIZES[1], tmp_path, "real")
    assert not wizard.ctx.simulated
    assert not {k: v for k, v in problems.items() if v}


def test_the_views_show_what_the_solve_found(sim_wizard, outcomes, tmp_path):
    sc, rel, ali = outcomes
    screens.render(sim_wizard, outcomes, SIZES[1], tmp_path, "v")
    plan = sim_wizard.page_of(PageId.TOPOLOGY).plan
    texts = {n for t in plan.text_items() for n in t.textItem.toPlainText().split(", ")}
    stops = [d for d in rel.result.ids if "@" in d]
    # every anchor and every stop is labelled (stops by their number), nothing twice
    assert {d for d in rel.result.ids if d.startswith("A")} <= texts
    assert {d.split("@")[1] for d in stops} <= texts
    page = sim_wizard.page_of(PageId.UNCERTAINTY)
    heat = page.heatmap
    v = ali.map.sigma3_m[np.isfinite(ali.map.sigma3_m)]
    assert heat.scale[0] == pytest.approx(v.min()) and heat.scale[1] <= v.max()
    # the ellipses' factor is in the legend and the scale bar states a length
    assert f"{heat.ellipse_scale:g}x enlarged" in heat.legend.getLabel(heat.ellipses).text
    if heat.ellipse_scale > 1:
        assert heat.scale_bar.isVisible() and " m on the ellipses" in heat.scale_bar.text
    # one colour for outliers, used by nothing else
    from app.gui import views

    outlier = views.RESIDUAL_CLASSES[-1][1]
    others = {views.ELLIPSE_COLOUR, views.ANCHOR_COLOUR, views.STOP_COLOUR,
              *(c for _, c, _ in views.RESIDUAL_CLASSES[:-1])}
    assert outlier not in others


def test_the_colour_scale_is_chosen_for_every_map(qtbot, outcomes):
    from app.gui.heatmap_view import HeatmapView

    _, _, ali = outcomes
    view = HeatmapView()
    qtbot.addWidget(view)
    view.set_map(ali.map)
    first = view.scale
    from dataclasses import replace

    better = replace(ali.map, sigma3_m=ali.map.sigma3_m * 0.5)
    view.set_map(better)
    assert view.scale == pytest.approx((first[0] * 0.5, first[1] * 0.5))
    view.stop()


def test_crowded_labels_do_not_overlap(qtbot):
    from app.gui.views import ElevationView

    view = ElevationView()
    qtbot.addWidget(view)
    view.resize(420, 260)
    view.show()
    # three anchors on one column 0.1-0.3 m apart and two on top of each other
    anchors = np.array([[0.3, 0.4, 2.6], [0.35, 9.0, 2.8], [0.3, 14.0, 3.1], [10.0, 0.3, 2.9],
                        [10.02, 14.0, 2.9], [19.7, 7.0, 2.5]])
    stops = np.array([[5.0, 5.0, 1.0], [6.0, 6.0, 1.2], [15.0, 4.0, 0.9]])
    view.set_data([f"A{k + 1}" for k in range(6)], anchors, stops, np.full((6, 2), 0.02),
                  np.zeros(6))
    qtbot.waitUntil(lambda: len(view.text_items()) > 0, timeout=2000)
    qtbot.wait(200)
    assert text_item_problems("elevation", view.text_items()) == []
    words = " ".join(t.textItem.toPlainText() for t in view.text_items())
    assert all(f"A{k + 1}" in words for k in range(6))
    assert plot_problems("elevation", view) == []
    view.stop()


def test_a_cluster_with_no_free_place_still_has_no_label_on_another(qtbot):
    """Forty stops within 5 m in a 40 m plot 300 px wide: not every label finds a free place;
    nearby points then share labels, none is lost and none covers another."""
    from app.gui.plot_labels import Labels, place_labels

    pw = pg.PlotWidget()
    qtbot.addWidget(pw)
    pw.resize(300, 220)
    pw.show()
    pw.setAspectLocked(True)
    xy = np.random.default_rng(1).uniform(-5, 5, (40, 2))
    pw.plot(xy[:, 0], xy[:, 1], pen=None, symbol="o")
    pw.getViewBox().disableAutoRange()
    pw.setXRange(-20, 20, padding=0)
    qtbot.wait(100)
    names = [str(k + 1) for k in range(40)]
    labels = Labels(pw.getPlotItem(), "#6a1b9a", point_size=8, bold=False)
    labels.set(names, xy)
    place_labels(pw.getPlotItem(), [labels])
    assert text_item_problems("cluster", labels.items) == []
    shown = [n for t in labels.items for n in t.textItem.toPlainText().split(", ")]
    assert sorted(shown, key=int) == names
    # more sharing than the fixed merge distance alone gives: the case this test is about
    from app.gui.plot_labels import merge_close

    px = np.array([[q.x(), q.y()] for q in (pw.getViewBox().mapViewToScene(pg.Point(*p))
                                             for p in xy)])
    assert len(labels.items) < len(merge_close(names, px))
    # labels pushed far out have a line to their point: each ends on a label's box
    assert labels.leader is not None
    xs, ys = labels.leader.getData()
    assert len(xs) >= 2 and len(xs) % 2 == 0
    vb = pw.getViewBox()
    boxes = [t.mapRectToScene(t.boundingRect()).adjusted(-1, -1, 1, 1) for t in labels.items]
    for x, y in zip(xs[1::2], ys[1::2]):
        end = vb.mapViewToScene(pg.Point(float(x), float(y)))
        assert any(b.contains(end) for b in boxes)


def test_the_checks_find_clipped_text_and_overlapping_labels(qtbot):
    w = QWidget()
    w.setMinimumSize(600, 80)  # an explicit minimum: the window's limits are not propagated
    row = QHBoxLayout(w)
    long = QPushButton("Calibrate every pair (simulated technician)")
    long.setFixedWidth(120)
    box = QCheckBox("Go on without hardware delays")
    box.setFixedWidth(90)
    label = QLabel("a label far too long for its room")
    label.setFixedWidth(60)
    short = QPushButton("OK")
    for x in (long, box, label, short):
        row.addWidget(x)
    qtbot.addWidget(w)
    w.show()
    found = widget_problems(w)
    assert any("'Calibrate every pair" in p for p in found)
    assert any("'Go on without" in p for p in found)
    assert any("'a label far too long" in p for p in found)
    assert not any("'OK'" in p for p in found)
    # two widgets on top of each other
    other = QLabel("over", w)
    other.setGeometry(long.geometry())
    other.show()
    assert sibling_problems(w)
    pw = pg.PlotWidget()
    qtbot.addWidget(pw)
    pw.resize(300, 200)
    pw.show()
    a, b = pg.TextItem("A1"), pg.TextItem("A2")
    for t in (a, b):
        pw.addItem(t)
        t.setPos(1.0, 1.0)
    qtbot.wait(50)
    assert text_item_problems("plot", [a, b]) == ["plot: labels 'A1' and 'A2' overlap"]


def test_every_page_is_readable_at_125_percent(tmp_path):
    """QT_SCALE_FACTOR needs a fresh process: the pages drawn there, the problems as JSON."""
    out = tmp_path / "screens125"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "QT_SCALE_FACTOR": "1.25",
           "QT_QPA_PLATFORM": "offscreen"}
    proc = subprocess.run([sys.executable, "-m", "tests.gui.screens", str(out),
                           *(f"{w}x{h}" for w, h in SIZES)], capture_output=True, text=True,
                          env=env, timeout=240, cwd=str(ROOT))
    assert proc.returncode == 0, proc.stderr[-3000:]
    problems = json.loads(proc.stdout.strip().splitlines()[-1])
    assert set(problems) == {f"{w}x{h}" for w, h in SIZES}
    assert not {(s, k): v for s, pages in problems.items() for k, v in pages.items() if v}
    assert "QWidget" not in proc.stderr and "Traceback" not in proc.stderr, proc.stderr[-2000:]
    from PySide6.QtGui import QImage

    img = QImage(str(out / "1000x700-05-uncertainty.png"))
    assert (img.width(), img.height()) == (1250, 875)  # drawn at 125 %
