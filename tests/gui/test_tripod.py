"""The topology page's "the tag rides on a tripod at ... m": the same option as
``--tag-height``, passed to the solves with the survey (and only to those)."""

from __future__ import annotations

import pytest

from app.core.site.flow import PageId
from tests.gui import screens


@pytest.fixture
def wizard(qtbot, tmp_path):
    from tests.gui.conftest import small_site

    w = screens.build(small_site(tmp_path / "hall.json"), str(tmp_path / "db.sqlite"))
    qtbot.addWidget(w)
    yield w
    w.shutdown()


def test_the_tripod_height_reaches_the_surveyed_solve_only(wizard, monkeypatch):
    ctx = wizard.ctx
    page = wizard.page_of(PageId.TOPOLOGY)
    calls = []
    monkeypatch.setattr(ctx.solver, "start", lambda fn, *a, **kw: calls.append(kw) or 1)
    monkeypatch.setattr(ctx, "survey_check", type("S", (), {"survey": object()})())
    monkeypatch.setattr(ctx, "bias_shape", lambda: None)  # no device has answered here
    assert not page.tripod_height.isEnabled()
    ctx.solve(True)
    assert calls[-1]["tag_height"] is None
    page.tripod.setChecked(True)
    page.tripod_height.setValue(1.35)
    assert page.tripod_height.isEnabled()
    assert ctx.steps.options.tag_height == (1.35, 0.02)
    ctx.solve(True)
    assert calls[-1]["tag_height"] == (1.35, 0.02)
    ctx.solve(False)  # the relative frame has no floor: a height means nothing there
    assert calls[-1]["tag_height"] is None
    page.tripod.setChecked(False)
    assert ctx.steps.options.tag_height is None
    ctx.solve(True)
    assert calls[-1]["tag_height"] is None

