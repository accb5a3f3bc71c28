"""Steps 4 and 5 controllers: the survey check, the aligned solve and its uncertainty map.

:func:`solve_task` is the one way the commissioning turns collected exchanges into a result
(the corrected ranges, the solve of eq. 16, the heatmap of eq. 18): the wizard runs it in its
background runner, the CLI on its own thread; the same exchanges give the same numbers.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from app.core.site.flow import PageId
from app.errors import QualityError
from app.workflow import accept, solver
from app.workflow import ranges as rg
from app.workflow.steps.base import Step, Task


@dataclass(frozen=True, eq=False)
class SolveOutcome:
    """One solve: its input, result, map (aligned solves) and pair residuals."""

    surveyed: bool
    data: object
    result: object
    map: object
    residuals: dict
    sigma_one_m: float
    rows: int
    dropped: int
    seconds: float
    #: The survey judged against the ranges (aligned solves; app.core.site.acceptance).
    acceptance: object = None


def solve_task(ex, cals, shape, anchors, tags, survey, *, sigma_uwb_m: float | None = None,
               heatmap_step_m: float | None = None, tag_height=None, device_offsets=False,
               progress=None, should_stop=None) -> SolveOutcome:
    """Ranges from the snapshot, the solve, and (with a survey) the acceptance gate and the
    heatmap.

    ``sigma_uwb_m`` None: the scatter of one range about its pair mean (estimated).
    ``tag_height``: (m, std m) of the tag stops (app.workflow.solver.solve), or None.
    """
    t0 = time.monotonic()
    data, sigma, rows, dropped = rg.solve_input(ex, cals, shape, anchors, tags)
    sig = sigma if sigma_uwb_m is None else sigma_uwb_m
    verdict = None
    if survey is None:
        res = solver.solve(data, None, sigma_uwb_m=sig, progress=progress, should_stop=should_stop)
    else:
        acc = accept.solve_and_accept(data, survey, sigma_uwb_m=sig, progress=progress,
                                      should_stop=should_stop, tag_height=tag_height,
                                      device_offsets=device_offsets)
        if acc.aligned is None:
            raise QualityError(accept.summary(acc.acceptance))
        res, verdict = acc.aligned, acc.acceptance
    m = solver.heatmap(res, step_m=heatmap_step_m) if (survey is not None and res.success) else None
    return SolveOutcome(survey is not None, data, res, m, solver.residuals(res, data), sigma, rows,
                        dropped, time.monotonic() - t0, verdict)


def take_outcome(session, out: SolveOutcome):
    """The flow's summary of a finished solve, put into the session; returns it."""
    status = solver.status(out.result, out.surveyed,
                           out.map.worst_sigma3_m if out.map is not None else float("nan"))
    if out.surveyed:
        session.acceptance = out.acceptance
        session.result = status
    else:
        session.topology = status
    return status


class SurveyStep(Step):
    """The surveyed anchors: a checked table (app.workflow.survey.SurveyCheck)."""

    page_id = PageId.SURVEY

    def set_survey(self, check) -> None:
        """A checked survey table (typed in the wizard, or the CLI's --survey file)."""
        self.ctx.survey = check
        self.ctx.session.survey = check.status
        verdict = self.verdict()
        if verdict.ok:
            self.finish(check)


class SolveStep(Step):
    """The aligned solve with the survey, and the uncertainty map."""

    page_id = PageId.UNCERTAINTY

    def __init__(self, ctx) -> None:
        super().__init__(ctx)
        self.outcome: SolveOutcome | None = None

    def solve_task(self, ex=None, surveyed: bool = True) -> Task:
        """The solve of ``ex`` (default: the topology's exchanges) as a :class:`Task`."""
        ctx = self.ctx
        ex = ctx.exchanges if ex is None else ex
        survey = ctx.survey.survey if (surveyed and ctx.survey is not None) else None
        return Task("solve", solve_task, (ex, dict(ctx.session.calibrations), ctx.bias_shape(),
                                          ctx.anchors, ctx.tags, survey),
                    {"sigma_uwb_m": ctx.options.sigma_uwb_m,
                     "heatmap_step_m": ctx.options.heatmap_step_m,
                     "tag_height": ctx.options.tag_height,
                     "device_offsets": ctx.options.device_offsets,
                     "progress": None, "should_stop": None})

    def start(self, now: float) -> None:
        super().start(now)
        ex = self.ctx.exchanges
        data_rows = len(ex) if ex is not None else 0
        self.progress = (0.0, f"solving with the survey ({data_rows} exchanges)")
        self.task = self.solve_task()

    def task_done(self, now: float, value: SolveOutcome) -> None:
        super().task_done(now, value)
        self.take(value)

    def take(self, out: SolveOutcome) -> None:
        """A finished solve (the wizard re-solves as data arrives: each one comes here)."""
        ctx = self.ctx
        status = take_outcome(ctx.session, out)
        if not out.surveyed:
            return
        self.outcome = out
        ctx.solve = out
        res, m = out.result, out.map
        if not res.success:
            self.fail(f"the solve did not succeed: {res.message}")
            return
        for w in res.warnings:
            self.say(w, "warning")
        self.say(f"solved: sigma_UWB {res.sigma_uwb_m:.3f} m, {status.outliers} outlier(s), "
                 f"3-sigma {_nanmin(m.sigma3_m):.3f} .. {m.worst_sigma3_m:.3f} m over "
                 f"{100 * m.covered:.0f} % of the floor")
        self.progress = (1.0, "solved")
        if self.verdict().ok:
            self.finish(out)


def _nanmin(v) -> float:
    v = np.asarray(v, dtype=float)
    v = v[np.isfinite(v)]
    return float(v.min()) if v.size else math.nan
