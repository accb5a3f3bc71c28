"""The surveyed anchor positions as a technician types them: checked cell by cell.

Rows are ``id, x, y, z, std_m`` as text, in metres. An empty coordinate means "not measured";
a row with only z is a height-only survey (installers usually know mounting heights). Each
problem names the row and column. The geometry is checked too: at least four anchors with
x, y and z, not on one line (the alignment would be undetermined), and a warning when they
are nearly in one plane (a mirrored solution then fits almost as well: raise one surveyed
anchor or survey one more at another height).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np

from app.core.site.acceptance import HEIGHT_RANGE_M, survey_units
from app.core.site.flow import MIN_SURVEYED_ANCHORS, SurveyStatus
from app.core.topology.data import Survey, read_survey

COLUMNS = ("id", "x", "y", "z", "std_m")
#: |x|, |y| beyond this is not a position in a building [m] (millimetres typed?).
MAX_HORIZONTAL_M = 2000.0
#: Heights outside this range are not a mounting height [m].
Z_RANGE_M = (-100.0, 300.0)
#: The surveyed anchors' distance from their common plane below which they count as coplanar [m].
COPLANAR_M = 0.15
#: Their spread across the line through them below which they count as collinear [m].
COLLINEAR_M = 0.5

_NUMBER = re.compile(r"^\s*([-+]?(?:\d+(?:[.,]\d*)?|[.,]\d+)(?:[eE][-+]?\d+)?)\s*(m|mm|cm)?\s*$")


@dataclass(frozen=True)
class CellProblem:
    """One bad cell: row (0-based), column name, message."""

    row: int
    column: str
    message: str
    line: int = 0

    def text(self) -> str:
        where = f"row {self.row + 1}" + (f" (line {self.line})" if self.line else "")
        return f"{where}, column '{self.column}': {self.message}"


@dataclass(frozen=True, eq=False)
class SurveyCheck:
    """The checked table: the survey (None when a cell is wrong), the flow's status, cells."""

    survey: Survey | None
    status: SurveyStatus
    problems: tuple[CellProblem, ...]


def parse_metres(text: str) -> float | None:
    """A coordinate typed in metres ("2.5", "2,5", "2.5 m"); None when empty.

    Raises ValueError with the reason for text that is not a number of metres.
    """
    t = (text or "").strip()
    if not t:
        return None
    m = _NUMBER.match(t)
    if not m:
        raise ValueError(f"'{t}' is not a number (metres, e.g. 2.75)")
    unit = m.group(2)
    if unit in ("mm", "cm"):
        raise ValueError(f"'{t}' is in {unit}; type metres (e.g. 2.75)")
    v = float(m.group(1).replace(",", "."))
    if not math.isfinite(v):
        raise ValueError(f"'{t}' is not a finite number")
    return v


def _geometry(ids: list[str], xyz: np.ndarray) -> tuple[list[str], list[str]]:
    errors, warnings = [], []
    if len(ids) < 2:
        return errors, warnings
    c = xyz - xyz.mean(axis=0)
    s = np.linalg.svd(c, compute_uv=False)
    spread = s / math.sqrt(len(ids))
    if len(ids) >= MIN_SURVEYED_ANCHORS and (len(s) < 2 or spread[1] < COLLINEAR_M):
        errors.append(f"the surveyed anchors {', '.join(ids)} lie nearly on one line; the "
                      "alignment cannot fix the rotation about it: survey an anchor off that line")
    elif len(ids) >= MIN_SURVEYED_ANCHORS and len(s) >= 3:
        # distance of each point from the best plane (third principal axis)
        _, _, vt = np.linalg.svd(c)
        off = np.abs(c @ vt[2])
        if off.max() < COPLANAR_M:
            warnings.append(f"the surveyed anchors {', '.join(ids)} are nearly in one plane "
                            f"(within {off.max() * 100:.0f} cm): a mirrored solution fits almost "
                            "as well; survey one anchor at a clearly different height if you can")
    return errors, warnings


def check_table(rows: Sequence[Sequence[str]], anchors: Iterable[str], *,
                lines: Sequence[int] | None = None, source: str = "survey table") -> SurveyCheck:
    """Check a table of text cells ``id, x, y, z[, std_m]`` against the site's anchors.

    ``lines`` (one per row) are the file lines of the rows, for messages.
    """
    anchors = list(anchors)
    problems: list[CellProblem] = magnitude_problems(rows)
    ids, xyz, std, kept = [], [], [], []
    seen: dict[str, int] = {}
    for r, row in enumerate(rows):
        cells = [str(c) if c is not None else "" for c in row] + [""] * (5 - len(row))
        if not any(c.strip() for c in cells[1:5]):
            continue  # no coordinate: that anchor is not surveyed
        dev = cells[0].strip()
        bad = False
        if not dev:
            problems.append(CellProblem(r, "id", "give the anchor's id"))
            bad = True
        elif dev not in anchors:
            problems.append(CellProblem(r, "id", f"'{dev}' is not an anchor of this site "
                                        f"({', '.join(anchors)})"))
            bad = True
        elif dev in seen:
            problems.append(CellProblem(r, "id", f"'{dev}' is already surveyed in row {seen[dev] + 1}"))
            bad = True
        vals = []
        unreadable = set()
        for col, text in zip(("x", "y", "z", "std_m"), cells[1:5]):
            try:
                v = parse_metres(text)
            except ValueError as exc:
                problems.append(CellProblem(r, col, str(exc)))
                bad = True
                unreadable.add(col)
                v = None
            vals.append(v)
        x, y, z, s = vals
        for col, v in (("x", x), ("y", y)):
            if v is not None and abs(v) > MAX_HORIZONTAL_M:
                problems.append(CellProblem(r, col, f"{v:g} m is not a possible coordinate "
                                            "(millimetres typed? use metres)"))
                bad = True
        if z is not None and not (Z_RANGE_M[0] <= z <= Z_RANGE_M[1]):
            problems.append(CellProblem(r, "z", f"{z:g} m is not a possible mounting height"))
            bad = True
        if (x is None) != (y is None) and not unreadable & {"x", "y"}:
            problems.append(CellProblem(r, "y" if y is None else "x",
                                        "give x and y together (or only z for a height)"))
            bad = True
        if x is None and y is None and z is None and s is not None:
            problems.append(CellProblem(r, "z", "a std but no coordinate: fill in x, y, z or only z"))
            bad = True
        if s is not None and not (0 < s <= 5.0):
            problems.append(CellProblem(r, "std_m", f"{s:g} m is not a survey uncertainty "
                                        "(a positive number of metres, e.g. 0.01)"))
            bad = True
        if not bad:
            seen[dev] = r
            kept.append(r)
            ids.append(dev)
            xyz.append([math.nan if v is None else v for v in (x, y, z)])
            std.append(math.nan if s is None else s)
    arr = np.array(xyz, dtype=float).reshape(-1, 3)
    full = [d for d, p in zip(ids, arr) if np.all(np.isfinite(p))]
    height = [d for d, p in zip(ids, arr) if np.isnan(p[0]) and np.isfinite(p[2])]
    errors, warnings = _geometry(full, arr[np.all(np.isfinite(arr), axis=1)])
    survey = None
    if lines is not None:
        problems = [CellProblem(p.row, p.column, p.message, int(lines[p.row])) for p in problems]
    if not problems and ids:
        survey = Survey.from_rows(ids, arr, std, source=source,
                                  lines=None if lines is None else [int(lines[r]) for r in kept])
    status = SurveyStatus(full=tuple(full), height_only=tuple(height),
                          errors=tuple(p.text() for p in problems) + tuple(errors),
                          warnings=tuple(warnings))
    return SurveyCheck(survey, status, tuple(problems))


def _quiet(text: str) -> float:
    try:
        v = parse_metres(text)
    except ValueError:
        return math.nan
    return math.nan if v is None else v


def magnitude_problems(rows: Sequence[Sequence[str]]) -> list[CellProblem]:
    """A table typed in cm or mm (app.core.site.acceptance.survey_units), else heights that
    are not mounting heights like the others."""
    idx, ids, raw = [], [], []
    for r, row in enumerate(rows):
        cells = [str(c) if c is not None else "" for c in row] + [""] * (5 - len(row))
        vals = [_quiet(t) for t in cells[1:4]]
        if any(math.isfinite(v) for v in vals):
            idx.append(r)
            ids.append(cells[0].strip() or f"row {r + 1}")
            raw.append(vals)
    if not raw:
        return []
    xyz = np.array(raw, dtype=float)
    unit = survey_units(xyz)
    if unit is not None:
        col = "z" if np.isfinite(xyz[:, 2]).any() else "x"
        return [CellProblem(idx[0], col, unit.message(ids))]
    z = xyz[:, 2]
    out = []
    for k in np.nonzero(np.isfinite(z))[0]:
        others = np.delete(z, k)
        others = others[np.isfinite(others)]
        ref = float(np.median(others)) if others.size else 3.0
        if not (HEIGHT_RANGE_M[0] <= z[k] <= HEIGHT_RANGE_M[1]) and abs(z[k] - ref) > 10.0:
            out.append(CellProblem(idx[k], "z", f"{z[k]:g} m is not a mounting height (the "
                                   f"others are about {ref:g} m): typed in cm or mm?"))
    return out


def read_table(path) -> tuple[list[list[str]], list[int]]:
    """A survey CSV as text rows (for the wizard's table) and their file lines; InputError
    naming file, line and column for a file that is not a survey."""
    s = read_survey(str(path))
    rows = []
    for d, p, sd in zip(s.ids, s.xyz_m, s.std_m):
        rows.append([d] + ["" if not np.isfinite(v) else f"{v:g}" for v in p]
                    + ["" if not np.isfinite(sd) else f"{sd:g}"])
    lines = [int(v) for v in s.lines] if s.lines is not None else [0] * len(rows)
    return rows, lines


def check_file(path, anchors: Iterable[str]) -> SurveyCheck:
    """Read a survey CSV and check it like the table (InputError for an unreadable file)."""
    rows, lines = read_table(path)
    return check_table(rows, anchors, lines=lines, source=str(path))
