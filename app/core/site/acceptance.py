"""Site acceptance: does the survey agree with the ranges? (paper Section III-C, eq. 16)

The ranges alone fix the anchors' shape up to a rigid motion (the relative solve, no
survey). A survey that is right differs from that shape, once it is moved and turned onto
the survey (a rigid fit, mirror allowed: ranges cannot tell a mirror image), only by the
survey's and the ranges' own errors. Rows that differ by more than ``k`` sigma contradict
the ranges; this module names them, says by how much, and names the likely cause:

* two rows swapped (exchanging their coordinates makes every row agree),
* the wrong unit (the survey's distances are 100 or 1000 times the ranges' ones),
* a typo in one cell (one row, one column off; the value the ranges put there).

:func:`survey_units` checks the numbers alone, before anything is recorded: heights of
hundreds or thousands and spans no UWB network covers are centimetres or millimetres.

The verdict (:class:`Acceptance`) also holds the aligned solve's chi2/dof and the survey
cells the aligned solve itself rejected (eq. 15 on the survey rows).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from app.core.site.survey_units import (HEIGHT_RANGE_M, MAX_SPAN_M, UNITS, UnitFinding,  # noqa: F401
                                   survey_units)

#: A row contradicts the ranges beyond this many sigma (two-sided, per degree of freedom).
K_SIGMA = 4.0
#: Smallest position tolerance of one surveyed row [m] (unmodelled errors: antenna phase
#: centre, the survey point on the housing).
FLOOR_M = 0.02
#: chi2/dof of the aligned solve above this: the ranges and the survey do not fit together.
MAX_CHI2_DOF = 4.0


@dataclass(frozen=True)
class RowFinding:
    """One surveyed row that contradicts the ranges.

    index: row (0-based) in the survey; line: file line (0 unknown); offset_m (3,): survey
    minus where the ranges put it [m] (NaN for coordinates not surveyed); distance_m its
    norm; sigmas: the normalised size (sqrt of chi2 over the row's coordinates);
    expected_m (3,): where the ranges put the row in the survey frame.
    """

    id: str
    index: int
    line: int
    offset_m: tuple[float, float, float]
    distance_m: float
    sigmas: float
    expected_m: tuple[float, float, float]

    def where(self) -> str:
        return f"row {self.index + 1}" + (f" (line {self.line})" if self.line else "") + \
            f" ({self.id})"


@dataclass(frozen=True)
class Acceptance:
    """The acceptance verdict: ``ok`` only when every check passed.

    rows: the contradicting rows; cause: ``"swap"``, ``"units"``, ``"typo"``, ``""``;
    messages: the blockers in plain words; notes: what was checked (passed ones too).
    """

    ok: bool
    rows: tuple[RowFinding, ...] = ()
    cause: str = ""
    messages: tuple[str, ...] = ()
    notes: tuple[str, ...] = ()
    chi2_dof: float = float("nan")
    swapped: tuple[str, ...] = ()
    unit: str = ""
    k_sigma: float = K_SIGMA

    def to_dict(self) -> dict:
        """The verdict for result.json (``acceptance``)."""
        return {"ok": self.ok, "cause": self.cause, "messages": list(self.messages),
                "notes": list(self.notes), "k_sigma": self.k_sigma,
                "chi2_dof": None if not math.isfinite(self.chi2_dof) else self.chi2_dof,
                "swapped": list(self.swapped), "unit": self.unit,
                "rows": [{"id": r.id, "row": r.index + 1, "line": r.line,
                          "offset_m": [None if not math.isfinite(v) else v for v in r.offset_m],
                          "distance_m": r.distance_m, "sigmas": r.sigmas} for r in self.rows]}


# --- survey against the ranges ---------------------------------------------------------------
def _kabsch(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation R, translation t with dst ~ R src + t (proper rotation)."""
    cs, cd = src.mean(0), dst.mean(0)
    h = (src - cs).T @ (dst - cd)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return r, cd - r @ cs


@dataclass(frozen=True)
class _Fit:
    placed_m: np.ndarray  # (k, 3) the ranges' positions in the survey frame
    norm2: np.ndarray  # (k,) chi2 of each row
    dof: np.ndarray  # (k,) surveyed coordinates of each row
    cost: float


def _skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrices [v]x of rows v (k, 3) -> (k, 3, 3)."""
    z = np.zeros(len(v))
    return np.stack([np.stack([z, -v[:, 2], v[:, 1]], -1),
                     np.stack([v[:, 2], z, -v[:, 0]], -1),
                     np.stack([-v[:, 1], v[:, 0], z], -1)], 1)


def _rotation(w: np.ndarray) -> np.ndarray:
    """The rotation matrix of rotation vector ``w`` (Rodrigues)."""
    angle = float(np.linalg.norm(w))
    k = _skew(w[None] / angle)[0] if angle > 0 else np.zeros((3, 3))
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


def _rigid_refine(src: np.ndarray, sv: np.ndarray, w: np.ndarray, mask: np.ndarray,
                  r: np.ndarray, t: np.ndarray, max_iter: int = 50) -> tuple:
    """R, t minimising sum over ``mask`` of ((R src + t - sv) w)^2 from the start (r, t):
    Gauss-Newton on a rotation increment (R <- exp([dw]x) R), a halved step where the
    cost would rise. Six unknowns: a few milliseconds, no optimiser library."""
    target = np.nan_to_num(sv)

    def cost(rr, tt):
        return float(((((src @ rr.T) + tt - target) * w)[mask] ** 2).sum())

    now = cost(r, t)
    for _ in range(max_iter):
        placed = src @ r.T
        e = ((placed + t - target) * w)[mask]
        jac = np.concatenate([-_skew(placed), np.broadcast_to(np.eye(3), (len(src), 3, 3))],
                             axis=2) * w[:, :, None]                        # (k, 3, 6)
        jm = jac[mask]
        step = np.linalg.lstsq(jm, -e, rcond=None)[0]
        for frac in (1.0, 0.5, 0.25, 0.125):
            rn, tn = _rotation(frac * step[:3]) @ r, t + frac * step[3:]
            new = cost(rn, tn)
            if new <= now:
                break
        else:
            break
        r, t, done = rn, tn, now - new <= 1e-15 * max(now, 1.0)
        now = new
        if done or np.abs(step).max() < 1e-12:
            break
    return r, t


def _fit(rel: np.ndarray, sv: np.ndarray, tol: np.ndarray, use: np.ndarray) -> _Fit | None:
    """Rigid fit (mirror allowed) of ``rel`` onto the rows ``use`` of ``sv``."""
    full = use & np.all(np.isfinite(sv), axis=1)
    if full.sum() < 3:
        return None
    best = None
    for mirror in (1.0, -1.0):
        src = rel * np.array([1.0, 1.0, mirror])
        r0, t0 = _kabsch(src[full], sv[full])
        mask = np.isfinite(sv) & use[:, None]
        r, t = _rigid_refine(src, sv, 1.0 / tol, mask, r0, t0)
        placed = src @ r.T + t
        e = np.where(np.isfinite(sv), (placed - np.nan_to_num(sv)) / tol, 0.0)
        norm2 = (e ** 2).sum(1)
        cost = float(norm2[use].sum())
        if best is None or cost < best.cost:
            best = _Fit(placed, norm2, np.isfinite(sv).sum(1), cost)
    return best


def _limit(dof: np.ndarray, k: float) -> np.ndarray:
    """chi2 of ``dof`` coordinates at the two-sided k-sigma probability."""
    from scipy.special import chdtri, ndtr  # the two functions, not scipy.stats (0.6 s)

    tail = 2.0 * float(ndtr(-k))                 # two-sided k-sigma tail, 1 - p
    return np.where(dof > 0, chdtri(np.maximum(dof, 1), tail), np.inf)


def _consistent(f: _Fit, use: np.ndarray, k: float) -> bool:
    """The kept rows together within the k-sigma probability (chi2 over their coordinates
    less the rigid motion's six): many rows each just inside their limit are not a fit."""
    dof = int(f.dof[use].sum()) - 6
    return dof <= 0 or f.cost <= float(_limit(np.array([dof]), k)[0])


def _robust(rel, sv, tol, k) -> _Fit | None:
    """The fit that leaves out the fewest rows (at most two) with every kept row agreeing,
    and the kept rows together too (:func:`_consistent`)."""
    n = len(sv)
    rows = np.arange(n)
    best = None
    for drop in (0, 1, 2):
        for out in itertools.combinations(rows, drop):
            use = np.ones(n, dtype=bool)
            use[list(out)] = False
            f = _fit(rel, sv, tol, use)
            if f is None:
                continue
            bad = f.norm2 > _limit(f.dof, k)
            # a fit whose kept rows do not agree together leaves at least one more row out
            count = int(bad.sum()) if _consistent(f, use, k) else max(int(bad.sum()), drop + 1)
            key = (count, f.cost if not bad[use].any() else np.inf, float(
                np.minimum(f.norm2, _limit(f.dof, k)).sum()))
            if best is None or key < best[0]:
                best = (key, f)
        if best is not None and best[0][0] <= drop:
            break
    return None if best is None else best[1]


def survey_vs_ranges(ids, xyz_m, std_m, relative_m, relative_sigma_m, *, lines=None,
                     k: float = K_SIGMA) -> Acceptance:
    """Compare surveyed rows with the ranges' shape (the relative solve of the same anchors).

    Parameters
    ----------
    ids : (k,) surveyed anchor ids. xyz_m : (k, 3) surveyed [m], NaN not surveyed.
    std_m : (k,) survey sigma [m]. relative_m : (k, 3) the same anchors from the ranges alone
        (any frame). relative_sigma_m : (k, 3) or (k,) their position sigma [m] per axis
        (x and y alike, z apart: heights are the least certain).
    """
    ids = list(ids)
    sv = np.asarray(xyz_m, dtype=float).reshape(-1, 3)
    rel = np.asarray(relative_m, dtype=float).reshape(-1, 3)
    std = np.nan_to_num(np.asarray(std_m, dtype=float), nan=0.01)
    rs = np.asarray(relative_sigma_m, dtype=float)
    rs = np.repeat(rs.reshape(-1, 1), 3, axis=1) if rs.ndim == 1 else rs.reshape(-1, 3)
    tol = np.sqrt(std[:, None] ** 2 + rs ** 2 + FLOOR_M ** 2)  # (k, 3) per coordinate
    lines = list(lines) if lines is not None else [0] * len(ids)
    fit = _robust(rel, sv, tol, k)
    if fit is None:
        return Acceptance(False, messages=("fewer than 3 anchors with x, y and z surveyed: "
                                           "the survey cannot be checked against the ranges",))
    bad = np.nonzero(fit.norm2 > _limit(fit.dof, k))[0]
    rows = tuple(_finding(i, ids, sv, fit, lines) for i in bad)
    notes = [f"survey against the ranges: {len(ids) - len(bad)} of {len(ids)} rows within "
             f"{k:g} sigma (largest offset "
             f"{max((r.distance_m for r in rows), default=_largest(sv, fit)):.3f} m)"]
    if not len(bad):
        if _consistent(fit, np.ones(len(sv), dtype=bool), k):
            return Acceptance(True, notes=tuple(notes))
        return Acceptance(False, messages=(
            f"the survey as a whole does not fit the ranges' shape (chi2 {fit.cost:.1f} over "
            f"{int(fit.dof.sum())} coordinates, every row alone within {k:g} sigma): check "
            "every row",), notes=tuple(notes))
    messages, cause, swapped, unit = [], "", (), ""
    scale = _scale(rel, sv)
    for u, f in UNITS:
        if abs(scale / f - 1.0) < 0.05:
            cause, unit = "units", u
            messages.append(f"the surveyed distances are {scale:.0f} times the ranged ones: the "
                            f"survey is in {u}; divide every coordinate by {f:g}")
    if not cause:
        swap = _swap(rel, sv, tol, k)
        # a swap frees no coordinate; leaving the flagged rows out frees their coordinates:
        # the swap is named only when it explains the residuals better than that, each
        # freed coordinate counted as two units of chi2 (Akaike), so that one bad row is
        # not blamed on two innocent ones
        kept = float(np.delete(fit.norm2, bad).sum())
        if swap is not None and not swap[1].cost < kept + 2.0 * float(fit.dof[bad].sum()):
            swap = None
        if swap is not None:
            (i, j), fixed = swap
            cause, swapped = "swap", (ids[i], ids[j])
            messages.append(f"rows {i + 1} ({ids[i]}) and {j + 1} ({ids[j]}) look swapped: "
                            "exchanged, every row agrees with the ranges")
            # the offsets of the two rows against where the ranges put those anchors
            placed = fixed.placed_m
            norm2 = fixed.norm2.copy()
            norm2[[i, j]] = [np.nansum(((sv[m] - placed[m]) / tol[m]) ** 2) for m in (i, j)]
            rows = tuple(_finding(m, ids, sv, _Fit(placed, norm2, fixed.dof, fixed.cost), lines)
                         for m in (i, j))
    if not cause and len(rows) == 1:
        r = rows[0]
        cells = [c for c in range(3) if np.isfinite(r.offset_m[c])
                 and abs(r.offset_m[c]) > k * tol[r.index, c]]
        if len(cells) == 1:
            c = cells[0]
            cause = "typo"
            messages.append(f"{r.where()}, column '{'xyz'[c]}': surveyed {sv[r.index, c]:.3f}, "
                            f"the ranges put it at {r.expected_m[c]:.3f} (a typo in that cell?)")
    for r in rows:
        off = ", ".join(f"{a} {v:+.3f}" for a, v in zip("xyz", r.offset_m) if np.isfinite(v))
        messages.append(f"{r.where()} contradicts the ranges by {r.distance_m:.3f} m "
                        f"({r.sigmas:.0f} sigma; survey minus ranges: {off} m)")
    return Acceptance(False, rows, cause, tuple(messages), tuple(notes), swapped=swapped,
                      unit=unit, k_sigma=k)


def _largest(sv, fit) -> float:
    e = np.where(np.isfinite(sv), sv - fit.placed_m, 0.0)
    return float(np.sqrt((e ** 2).sum(1)).max()) if len(e) else 0.0


def _finding(i, ids, sv, fit, lines) -> RowFinding:
    off = np.where(np.isfinite(sv[i]), sv[i] - fit.placed_m[i], np.nan)
    return RowFinding(ids[i], int(i), int(lines[i]), tuple(float(v) for v in off),
                      float(np.sqrt(np.nansum(off ** 2))), float(math.sqrt(fit.norm2[i])),
                      tuple(float(v) for v in fit.placed_m[i]))


def _scale(rel, sv) -> float:
    """Surveyed over ranged distances between the fully surveyed rows (median ratio)."""
    full = np.all(np.isfinite(sv), axis=1)
    a, b = rel[full], sv[full]
    ratios = []
    for i, j in itertools.combinations(range(len(a)), 2):
        dr = np.linalg.norm(a[i] - a[j])
        if dr > 0.5:
            ratios.append(np.linalg.norm(b[i] - b[j]) / dr)
    return float(np.median(ratios)) if ratios else 1.0


def _swap(rel, sv, tol, k):
    """The pair of rows whose exchange makes every row agree (the cheapest such) and that
    fit (rows in the exchanged order), or None."""
    best = None
    for i, j in itertools.combinations(range(len(sv)), 2):
        s2 = sv.copy()
        s2[[i, j]] = s2[[j, i]]
        t2 = tol.copy()
        t2[[i, j]] = t2[[j, i]]
        f = _fit(rel, s2, t2, np.ones(len(sv), dtype=bool))
        if f is None or np.any(f.norm2 > _limit(f.dof, k)):
            continue
        if best is None or f.cost < best[0]:
            best = (f.cost, (i, j), f)
    return None if best is None else (best[1], best[2])


def assess(survey, relative, aligned=None, *, k: float = K_SIGMA,
           max_chi2_dof: float = MAX_CHI2_DOF) -> Acceptance:
    """The acceptance verdict of a survey given the relative and the aligned solve.

    ``survey`` an app.core.topology.data.Survey; ``relative`` the TopologyResult of the same
    ranges without the survey; ``aligned`` the one with it (its chi2/dof and the survey
    cells it rejected count too).
    """
    if relative is None:
        return _aligned_only(aligned, max_chi2_dof)
    ids = [d for d in survey.ids if d in relative.ids]
    missing = [d for d in survey.ids if d not in relative.ids]
    rows = [survey.ids.index(d) for d in ids]
    rel = np.array([relative.position(d) for d in ids]).reshape(-1, 3)
    # per-axis sigma of the anchors from the ranges: gauge-free enough for a tolerance (the
    # anchors that fix the relative frame have none, so the median of the others); x and y
    # alike (the fit turns about z), z apart (heights are the least certain)
    d3 = np.array([np.sqrt(np.clip(np.diag(relative.marginal(d)), 0, None)) for d in ids])
    med = [float(np.median(c[c > 0])) if np.any(c > 0) else 0.0 for c in d3.T]
    h = math.hypot(med[0], med[1]) / math.sqrt(2)
    rel_sigma = np.tile([h, h, med[2]], (len(ids), 1))
    lines = survey.lines[rows] if survey.lines is not None else None
    v = survey_vs_ranges(ids, survey.xyz_m[rows], survey.std_m[rows], rel, rel_sigma,
                         lines=lines, k=k)
    messages, notes = list(v.messages), list(v.notes)
    if relative.dof > 0 and not relative.chi2 / relative.dof <= max_chi2_dof:
        # the ranges do not fit even without the survey: no row can be blamed with confidence
        messages.insert(0, f"the ranges alone do not fit together (chi2/dof "
                           f"{relative.chi2 / relative.dof:.1f} without the survey, at most "
                           f"{max_chi2_dof:g}): the rows below may be innocent; record the tag "
                           "stops again (a tag moved while recording?)")
    if missing:
        messages.append(f"{', '.join(missing)}: surveyed but not located from the ranges")
    chi2_dof = float("nan")
    if aligned is not None:
        cells = [o for o in aligned.outliers if o.coord is not None]
        for o in cells if v.ok else ():
            messages.append(f"the solve rejected the surveyed {o.coord} of {o.from_id} "
                            f"({o.residual_m:+.3f} m, {o.normalised:+.1f} sigma)")
        if aligned.dof > 0:
            chi2_dof = float(aligned.chi2 / aligned.dof)
            notes.append(f"chi2/dof of the aligned solve {chi2_dof:.2f} (at most "
                         f"{max_chi2_dof:g})")
            if not chi2_dof <= max_chi2_dof:
                messages.append(f"chi2/dof of the aligned solve is {chi2_dof:.1f} (at most "
                                f"{max_chi2_dof:g}): the survey and the ranges do not fit together")
        if not aligned.success:
            messages.append(f"the aligned solve did not succeed: {aligned.message}")
    ok = v.ok and not messages
    return Acceptance(ok, v.rows, v.cause, tuple(messages), tuple(notes), chi2_dof, v.swapped,
                      v.unit, k)


def _aligned_only(aligned, max_chi2_dof: float) -> Acceptance:
    """Without a relative solve (the ranges alone leave the shape free): the aligned solve's
    chi2/dof and rejected survey cells only."""
    note = ("the ranges alone do not fix the anchors' shape: the survey was checked by the "
            "aligned solve only")
    if aligned is None:
        return Acceptance(False, messages=("neither solve could be computed", note))
    messages = [f"the solve rejected the surveyed {o.coord} of {o.from_id} "
                f"({o.residual_m:+.3f} m, {o.normalised:+.1f} sigma)"
                for o in aligned.outliers if o.coord is not None]
    chi2_dof = float(aligned.chi2 / aligned.dof) if aligned.dof > 0 else float("nan")
    if not chi2_dof <= max_chi2_dof:
        messages.append(f"chi2/dof of the aligned solve is {chi2_dof:.1f} (at most "
                        f"{max_chi2_dof:g}): the survey and the ranges do not fit together")
    return Acceptance(not messages, messages=tuple(messages), notes=(note,), chi2_dof=chi2_dof)
