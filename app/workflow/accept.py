"""The acceptance gate as the commands and the wizard run it (app.core.site.acceptance).

:func:`solve_and_accept` solves with the survey and without it (the ranges' own shape), and
judges the survey against the ranges. A survey so wrong that the aligned solve cannot even
be computed is still judged from the relative solve, so the technician learns which rows
are wrong instead of reading a solver error.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

from app.core.site.acceptance import Acceptance, assess
from app.core.topology.data import RangeData, Survey
from app.errors import CalibrationError, QualityError
from app.workflow import solver

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class Accepted:
    """The aligned result (None when it could not be computed), the relative one, the verdict."""

    aligned: object
    relative: object
    acceptance: Acceptance
    error: str = ""


def solve_and_accept(data: RangeData, survey: Survey, *, sigma_uwb_m: float | None = None,
                     progress=None, should_stop=None, relative=None,
                     tag_height: tuple[float, float] | None = None,
                     device_offsets: bool = False) -> Accepted:
    """Both solves and the verdict. ``relative``: a relative solve of the same data already
    at hand (else it is computed). ``tag_height``: (m, std m) of the tag stops, for the
    aligned solve (app.workflow.solver.solve); ``device_offsets``: one range offset per device
    in the aligned solve."""
    error = ""
    try:
        aligned = solver.solve(data, survey, sigma_uwb_m=sigma_uwb_m, progress=progress,
                               should_stop=should_stop, tag_height=tag_height,
                               device_offsets=device_offsets)
    except CalibrationError as exc:
        aligned, error = None, str(exc)
    if relative is None:
        try:
            relative = solver.solve(data, None, sigma_uwb_m=sigma_uwb_m, should_stop=should_stop)
        except CalibrationError as exc:  # the ranges alone do not fix the shape
            log.info("relative solve: %s", exc)
            relative = None
    verdict = assess(survey, relative, aligned)
    if error and verdict.ok:
        verdict = Acceptance(False, messages=(f"the solve with the survey failed: {error}",),
                             notes=verdict.notes)
    return Accepted(aligned, relative, verdict, error)


def summary(verdict: Acceptance) -> str:
    """One line for the CLI: what contradicts the ranges and why."""
    return "the survey contradicts the ranges: " + "; ".join(verdict.messages)


def require(verdict: Acceptance, where: str = "") -> None:
    """QualityError (exit 1) naming the rows unless the site is accepted."""
    if not verdict.ok:
        raise QualityError(summary(verdict) + (f" ({where})" if where else ""))


def final_checks(report, where: str) -> None:
    """``uwbc commission``'s verdict after writing: the survey against the ranges, then the
    share of verification points inside their 3-sigma (QualityError, exit 1)."""
    from app.core.site.flow import MIN_VERIFIED_SHARE
    from app.workflow import verify

    require(report.acceptance, where)
    checks = report.verification
    if checks is not None and sum(c.passed for c in checks) < MIN_VERIFIED_SHARE * len(checks):
        raise QualityError(f"{verify.summary(checks)}: fewer than {100 * MIN_VERIFIED_SHARE:.0f} "
                           f"% ({where})")
