"""The wizard never says "commissioned" for a survey that contradicts the ranges.

The verdicts come from real solves of a synthetic hall (tests.fixtures.scenarios) with its survey
as measured, with two rows swapped, and with one cell mistyped; the wizard shows them
through the same SolveOutcome path as its background solves.
"""

from __future__ import annotations

import numpy as np
import pytest

from tests.fixtures import scenarios
from app.core.site.flow import PageId, Verdict
from app.core.topology.data import Survey
from app.gui.context import SolveOutcome
from app.workflow import accept, solver

COMMISSIONED = "The site is commissioned"


def _outcome(xyz=None, seed=2):
    sc = scenarios.hall(seed, nlos_fraction=0.05, survey="corners+heights", repeats=10)
    sv = sc.survey if xyz is None else Survey.from_rows(sc.survey.ids, xyz, sc.survey.std_m)
    acc = accept.solve_and_accept(sc.ranges, sv, sigma_uwb_m=sc.sigma_uwb_m)
    res = acc.aligned
    return sc, SolveOutcome(True, sc.ranges, res, solver.heatmap(res), {}, sc.sigma_uwb_m,
                            sc.ranges.n_rows, 0, 0.1, acc.acceptance)


def _show(wizard, out):
    wizard.ctx.take_outcome(out)
    page = wizard.page_of(PageId.UNCERTAINTY)
    page.tick()
    return page


def _swapped(sc):
    xyz = sc.survey.xyz_m.copy()
    xyz[[0, 2]] = xyz[[2, 0]]
    return xyz


def test_a_good_survey_is_commissioned(wizard):
    _, out = _outcome()
    page = _show(wizard, out)
    assert page.isComplete()
    assert COMMISSIONED in page.verdict.text()


@pytest.mark.parametrize("case", ["swap", "typo"])
def test_a_bad_survey_is_never_commissioned_and_the_rows_are_named(wizard, case):
    sc = scenarios.hall(2, survey="corners+heights")
    xyz = _swapped(sc) if case == "swap" else sc.survey.xyz_m.copy()
    if case == "typo":
        xyz[1, 1] += 4.0
    _, out = _outcome(xyz)
    page = _show(wizard, out)
    text = page.verdict.text()
    assert not page.isComplete()
    assert COMMISSIONED not in text
    ids = sc.survey.ids
    if case == "swap":
        assert f"rows 1 ({ids[0]}) and 3 ({ids[2]}) look swapped" in text
    else:
        assert f"row 2 ({ids[1]}), column &#x27;y&#x27;" in text or f"row 2 ({ids[1]}), column 'y'" in text
    # a later good solve clears it
    _, good = _outcome()
    page = _show(wizard, good)
    assert page.isComplete() and COMMISSIONED in page.verdict.text()


def test_every_note_can_be_read(wizard, qtbot):
    page = wizard.page_of(PageId.WELCOME)
    notes = tuple(f"note number {k}" for k in range(10))
    page.verdict.show_verdict(Verdict(True, (), notes))
    from app.gui.widgets import NOTES_SHOWN

    last = f"note number {NOTES_SHOWN - 1}"
    assert last in page.verdict.text() and f"note number {NOTES_SHOWN}" not in page.verdict.text()
    assert f"{10 - NOTES_SHOWN} more notes" in page.verdict.text()
    page.verdict.linkActivated.emit("#notes")  # the technician clicks "show all"
    assert all(n in page.verdict.text() for n in notes)
    page.verdict.linkActivated.emit("#notes")
    assert "note number 9" not in page.verdict.text()
