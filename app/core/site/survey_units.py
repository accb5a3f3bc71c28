"""A survey typed in centimetres or millimetres, recognised from its numbers alone.

Heights of hundreds or thousands and spans no UWB network covers are centimetres or
millimetres (app.core.site.acceptance re-exports these names; it also finds a unit from the
range-implied distances between surveyed anchors).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Unit factors recognised (surveys typed in centimetres or millimetres).
UNITS = (("cm", 100.0), ("mm", 1000.0))
#: Plausible mounting heights [m] and the largest span of one UWB network [m].
HEIGHT_RANGE_M = (-5.0, 40.0)
MAX_SPAN_M = 400.0


@dataclass(frozen=True)
class UnitFinding:
    """A survey whose numbers are in another unit: unit, factor, why, converted rows."""

    unit: str
    factor: float
    reason: str
    converted_m: np.ndarray

    def message(self, ids) -> str:
        rows = []
        for d, p in zip(ids, self.converted_m):
            rows.append(f"{d} " + ",".join("" if not np.isfinite(v) else f"{v:.3f}" for v in p))
        return (f"the survey looks typed in {self.unit} ({self.reason}); give metres: "
                + "; ".join(rows))


def survey_units(xyz_m) -> UnitFinding | None:
    """Centimetres or millimetres recognised from the magnitudes alone, else None.

    ``xyz_m`` (k, 3), NaN where not surveyed. In metres a survey has mounting heights
    within HEIGHT_RANGE_M and spans at most MAX_SPAN_M; a unit is named only when the
    metre reading is implausible and the converted one plausible.
    """
    xyz = np.asarray(xyz_m, dtype=float).reshape(-1, 3)
    z = xyz[:, 2][np.isfinite(xyz[:, 2])]
    full = xyz[np.all(np.isfinite(xyz), axis=1)]
    span = _span(full)

    def plausible(f: float) -> bool:
        """The bulk of the heights a mounting height and the span one network's."""
        heights = z.size == 0 or 0.5 <= float(np.median(np.abs(z))) / f <= HEIGHT_RANGE_M[1]
        return heights and span / f <= MAX_SPAN_M

    if plausible(1.0):
        return None
    fits = [(u, f) for u, f in UNITS if plausible(f)]
    if not fits:
        return None
    # the unit that makes heights most like a ceiling (about 3 m), else spans like a hall
    if z.size:
        u, f = min(fits, key=lambda uf: abs(math.log(max(np.median(np.abs(z)) / uf[1], 1e-6) / 3.0)))
        why = f"heights of {np.median(z):g} are {np.median(z) / f:.2f} m in {u}"
    else:
        u, f = min(fits, key=lambda uf: abs(math.log(max(span / uf[1], 1e-6) / 30.0)))
        why = f"anchors {span:g} apart are {span / f:.1f} m in {u}"
    return UnitFinding(u, f, why, xyz / f)


def _span(p: np.ndarray) -> float:
    if len(p) < 2:
        return 0.0
    d = p[:, None, :] - p[None, :, :]
    return float(np.sqrt((d ** 2).sum(-1)).max())
