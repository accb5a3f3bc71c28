"""A floor plan placed by two points lands where its coordinates say, in the PNG and the view."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PySide6.QtCore import QPointF
from PySide6.QtGui import QColor, QImage

from app.core import floorplan

from tests.fixtures import scenarios
from app.workflow import solver


def _plan_image(path):
    img = QImage(400, 300, QImage.Format.Format_RGB32)
    img.fill(QColor(255, 255, 255))
    for u in range(100, 121):
        for v in range(50, 71):
            img.setPixelColor(u, v, QColor(230, 0, 0))
    img.save(str(path))
    return path


def _placement(tmp_path):
    _plan_image(tmp_path / "hall.png")
    doc = {"image": "hall.png", "points": [{"pixel": [0, 300], "x": 0.0, "y": 0.0},
                                           {"pixel": [400, 0], "x": 20.0, "y": 15.0}]}
    (tmp_path / "plan.json").write_text(json.dumps(doc))
    return floorplan.load(tmp_path / "plan.json")


def test_two_points_fix_scale_rotation_and_the_flipped_rows():
    plan = floorplan.place([[0, 0], [100, 0]], [[5, 5], [5, 15]])  # rotated by 90 degrees
    np.testing.assert_allclose(plan.to_world([[0, 0], [100, 0], [0, 100]]),
                               [[5, 5], [5, 15], [15, 5]], atol=1e-9)
    assert plan.metres_per_pixel == pytest.approx(0.1)
    anchors = {"A1": (0.0, 0.0, 2.5), "A3": (20.0, 15.0, 2.8)}
    by_anchor = floorplan.place([[0, 300], [400, 0]], [anchors["A1"][:2], anchors["A3"][:2]])
    np.testing.assert_allclose(by_anchor.to_world([[110, 60]]), [[5.5, 12.0]])


def test_the_plan_appears_under_the_map_where_its_coordinates_say(qapp, tmp_path):
    from app.gui.heatmap_image import render_png
    from app.gui.heatmap_view import HeatmapView

    plan = _placement(tmp_path)
    sc = scenarios.hall(3, survey="corners+heights", repeats=3)
    res = solver.solve(sc.ranges, sc.survey, sigma_uwb_m=sc.sigma_uwb_m)
    m = solver.heatmap(res, step_m=0.1)
    g = m.grid
    render_png(tmp_path / "map.png", g, list(m.ellipsoids), plan=plan)
    render_png(tmp_path / "bare.png", g, list(m.ellipsoids))
    img, bare = QImage(str(tmp_path / "map.png")), QImage(str(tmp_path / "bare.png"))
    # the map's own pixel mapping (render_png: 80 px left, 70 px top, 170 px right margin)
    x0, x1 = g.x_m[0] - g.step_m / 2, g.x_m[-1] + g.step_m / 2
    y1 = g.y_m[-1] + g.step_m / 2
    scale = (img.width() - 80 - 170) / (x1 - x0)

    def pixel(x, y):
        return img.pixelColor(int(80 + (x - x0) * scale), int(70 + (y1 - y) * scale))

    red = pixel(5.5, 12.0)  # the plan's red block
    assert red.red() > red.green() + 60, red.name()
    away = pixel(12.0, 5.0)
    assert not away.red() > away.green() + 60
    plain = bare.pixelColor(int(80 + (5.5 - x0) * scale), int(70 + (y1 - 12.0) * scale))
    assert not plain.red() > plain.green() + 60  # the red comes from the plan
    view = HeatmapView()
    view.set_floor_plan(plan)
    p = view.floor_plan.mapToParent(QPointF(110, 60))
    assert (p.x(), p.y()) == pytest.approx((5.5, 12.0))
    view.stop()
