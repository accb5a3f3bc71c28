"""A floor plan placed by two points lands where its coordinates say, in the PNG and the view."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PySide6.QtCore import QPointF
from PySide6.QtGui import QColor, QImage

from app.core.site import floorplan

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


def _outcomes(seed=3):
    from app.gui.context import SolveOutcome

    sc = scenarios.hall(seed, survey="corners+heights", repeats=3)
    rel = solver.solve(sc.ranges, None, sigma_uwb_m=sc.sigma_uwb_m)
    al = solver.solve(sc.ranges, sc.survey, sigma_uwb_m=sc.sigma_uwb_m)

    def outcome(res, surveyed):
        return SolveOutcome(surveyed, sc.ranges, res, solver.heatmap(res) if surveyed else None,
                            {}, sc.sigma_uwb_m, sc.ranges.n_rows, 0, 0.1, None)

    return sc, outcome(rel, False), outcome(al, True)


def test_the_plan_appears_under_the_topology_once_the_survey_has_aligned_it(wizard, tmp_path):
    from app.core.site.flow import PageId

    plan = _placement(tmp_path)
    sc, rel, al = _outcomes()
    page = wizard.page_of(PageId.TOPOLOGY)
    wizard.ctx.take_outcome(rel)
    assert page.plan.floor_plan is None and "none loaded" in page.plan_note.text()
    wizard.ctx.floor_plan = plan  # loaded on the uncertainty page
    page.show_floor_plan()
    assert page.plan.floor_plan is None and "cannot be shown here yet" in page.plan_note.text()
    wizard.ctx.take_outcome(al)  # the survey aligned the anchors
    item = page.plan.floor_plan
    assert item is not None and "placed in this frame" in page.plan_note.text()
    # truth: each anchor's true position, as a pixel of the plan, lands in the topology view
    # where the relative solve (no survey) put that anchor
    a = plan.affine_m
    res = rel.result
    anchors = [d for d, r in zip(res.ids, res.roles) if r == "anchor"]
    for d in anchors:
        u, v = np.linalg.solve(a[:, :2], sc.position(d)[:2] - a[:, 2])
        p = item.mapToParent(QPointF(u, v))
        assert np.hypot(p.x() - res.position(d)[0], p.y() - res.position(d)[1]) < 0.1, d
    # the relative frame is not the site's: the plan is not simply placed as in the site frame
    site = floorplan.place([[0, 300], [400, 0]], [[0, 0], [20, 15]])
    corner = item.mapToParent(QPointF(400, 0))
    assert not np.allclose([corner.x(), corner.y()], site.to_world([[400, 0]])[0], atol=0.5)
    wizard.ctx.floor_plan = None
    page.show_floor_plan()
    assert page.plan.floor_plan is None


def _pdf_plan(path, pages=1):
    """A PDF of 400 x 300 pt pages made by Qt's own writer; page 1 has a red block at
    points (100..120, 50..70), the others a blue one."""
    from PySide6.QtCore import QMarginsF, QRectF, QSizeF
    from PySide6.QtGui import QPageLayout, QPageSize, QPainter, QPdfWriter

    w = QPdfWriter(str(path))
    w.setResolution(72)  # painter units are points
    w.setPageLayout(QPageLayout(QPageSize(QSizeF(400, 300), QPageSize.Unit.Point),
                                QPageLayout.Orientation.Portrait, QMarginsF(0, 0, 0, 0)))
    p = QPainter(w)
    for k in range(pages):
        if k:
            w.newPage()
        p.fillRect(QRectF(100, 50, 20, 20), QColor(230, 0, 0) if k == 0 else QColor(0, 0, 230))
    p.end()
    return path


@pytest.mark.skipif(__import__("shutil").which("pdftoppm") is None,
                    reason="poppler-utils not installed (packaging/system-deps.sh installs it)")
def test_a_pdf_page_is_a_floor_plan_placed_like_a_picture(tmp_path):
    from app.workflow.floorplans import load_plan

    _pdf_plan(tmp_path / "hall.pdf", pages=2)
    for page, colour in ((1, "red"), (2, "blue")):
        doc = {"image": "hall.pdf", "page": page, "dpi": 144,  # 2 pixels per point
               "points": [{"pixel": [0, 600], "x": 0.0, "y": 0.0},
                          {"pixel": [800, 0], "x": 20.0, "y": 15.0}]}
        (tmp_path / "plan.json").write_text(json.dumps(doc))
        plan = load_plan(tmp_path / "plan.json")
        img = QImage(str(plan.image))
        assert (img.width(), img.height()) == (800, 600)
        c = img.pixelColor(220, 120)  # point (110, 60): the block's centre
        assert (c.red() > 180 and c.blue() < 80) if colour == "red" else (c.blue() > 180 and c.red() < 80)
        assert img.pixelColor(600, 400).lightness() > 240  # white elsewhere
        # placed like a picture: the block's centre where the two points say
        np.testing.assert_allclose(plan.to_world([[220, 120]]), [[5.5, 12.0]], atol=1e-9)


def test_a_pdf_plan_that_cannot_be_rendered_is_one_line_naming_the_file(tmp_path, monkeypatch):
    import shutil

    from app.errors import InputError
    from app.workflow import floorplans

    def placement(image, page=1):
        doc = {"image": image, "page": page, "points": [{"pixel": [0, 300], "x": 0.0, "y": 0.0},
                                                        {"pixel": [400, 0], "x": 20.0, "y": 15.0}]}
        (tmp_path / "plan.json").write_text(json.dumps(doc))
        return tmp_path / "plan.json"

    (tmp_path / "bad.pdf").write_text("not a PDF at all\n")
    cases = [placement("bad.pdf")]
    if shutil.which("pdftoppm"):
        _pdf_plan(tmp_path / "one.pdf")
        cases.append(placement("one.pdf", page=3))  # the PDF has one page
    for path in cases:
        with pytest.raises(InputError) as e:
            floorplans.load_plan(path)
        msg = str(e.value)
        assert "\n" not in msg and str(tmp_path) in msg and ".pdf" in msg, msg
    monkeypatch.setattr(shutil, "which", lambda name: None)  # pdftoppm missing
    with pytest.raises(InputError) as e:
        floorplans.load_plan(placement("bad.pdf"))
    assert "\n" not in str(e.value) and "bad.pdf" in str(e.value) and "poppler-utils" in str(e.value)
    with pytest.raises(InputError, match="page"):
        floorplan.load(placement("bad.pdf", page=0))


def test_a_survey_that_contradicts_the_ranges_places_no_plan_under_the_topology(wizard, tmp_path):
    from dataclasses import replace

    from app.core.site.acceptance import Acceptance
    from app.core.site.flow import PageId

    plan = _placement(tmp_path)
    _, rel, al = _outcomes()
    page = wizard.page_of(PageId.TOPOLOGY)
    wizard.ctx.floor_plan = plan
    wizard.ctx.take_outcome(rel)
    wizard.ctx.take_outcome(replace(al, acceptance=Acceptance(False, messages=("rows swapped",))))
    assert page.plan.floor_plan is None and "contradicts the ranges" in page.plan_note.text()
