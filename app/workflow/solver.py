"""The one place where the commissioning calls system calibration (app.core topology,
heatmap, result JSON) and writes its files. Keep every such call here.

* solve: topology discovery with geometric alignment (paper eq. 14-16), outliers (eq. 15)
  and the Laplace covariance.
* heatmap: the predicted tag localization error over the floor (eq. 18) and the anchors'
  3-sigma ellipsoids.
* files: the result JSON, the anchor coordinates (csv, json, lps-yaml), the heatmap CSV.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from app.core import heatmap as hm
from app.core.flow import ResultStatus
from app.core.outputs import lps_yaml, write_text
from app.core.ranging_data import RangeData, Survey
from app.core.tables import format_float, write_csv
from app.core.topology import SolveOptions, TopologyResult, solve_topology
from app.core.topology_io import result_to_dict, write_json

Progress = Callable[[float, str], None]


def solve(data: RangeData, survey: Survey | None, *, sigma_uwb_m: float | None = None,
          sigma_ga_m: float = 0.01, progress: Progress | None = None,
          should_stop: Callable[[], bool] | None = None) -> TopologyResult:
    """Anchor and tag-stop positions with covariances (relative without a survey)."""
    opts = SolveOptions(sigma_uwb_m=sigma_uwb_m, sigma_ga_m=sigma_ga_m)
    return solve_topology(data, survey, opts, progress=progress, should_stop=should_stop)


@dataclass(frozen=True, eq=False)
class Map:
    """The heatmap of a result and the anchors' ellipses, ready to draw or write.

    x_m (nx,), y_m (ny,) cell centres; sigma3_m (ny, nx) [m], NaN where fewer than 3 anchors
    are in range; anchors: ids, positions (k, 3) [m], xy ellipses (k, 2) semi-axes [m] and
    angles (k,) [rad]; xz ellipses likewise for the elevation view.
    """

    grid: object
    x_m: np.ndarray
    y_m: np.ndarray
    z_m: float
    sigma3_m: np.ndarray
    anchor_ids: tuple[str, ...]
    anchors_m: np.ndarray
    xy_axes_m: np.ndarray
    xy_angle_rad: np.ndarray
    xz_axes_m: np.ndarray
    xz_angle_rad: np.ndarray
    ellipsoids: tuple

    @property
    def worst_sigma3_m(self) -> float:
        """The largest 3-sigma error among covered cells (NaN when none is covered)."""
        v = self.sigma3_m[np.isfinite(self.sigma3_m)]
        return float(v.max()) if v.size else float("nan")

    @property
    def covered(self) -> float:
        """Share of cells that see at least 3 anchors."""
        return float(np.isfinite(self.sigma3_m).mean()) if self.sigma3_m.size else 0.0


def _shadow(cov2: np.ndarray, k: float = 3.0) -> tuple[np.ndarray, float]:
    """Semi-axes [m] and angle [rad] of the k-sigma ellipse of a 2 x 2 covariance."""
    w, v = np.linalg.eigh(0.5 * (cov2 + cov2.T))
    w = np.clip(w, 0.0, None)
    order = np.argsort(w)[::-1]
    major = v[:, order[0]]
    return k * np.sqrt(w[order]), math.atan2(major[1], major[0])


def xy_ellipses(result: TopologyResult, k: float = 3.0):
    """Anchors' k-sigma ellipses on the floor: ids, centres (n, 3) [m], semi-axes (n, 2) [m],
    angles (n,) [rad] (the xy shadows of the ellipsoids, paper Fig. 8)."""
    idx = [i for i, r in enumerate(result.roles) if r == "anchor"]
    shadows = [_shadow(result.marginals_m2[i][:2, :2], k) for i in idx]
    return ([result.ids[i] for i in idx], result.positions_m[idx],
            np.array([a for a, _ in shadows]).reshape(-1, 2), np.array([t for _, t in shadows]))


def heatmap(result: TopologyResult, *, step_m: float | None = None, z_m: float | None = None,
            bounds=None) -> Map:
    """Eq. 18 over the floor at the tag height, with the anchors' 3-sigma ellipses."""
    grid = hm.heatmap_grid(result, bounds=bounds, step_m=step_m, z_m=z_m)
    ells = hm.anchor_ellipsoids(result)
    ids = tuple(e.id for e in ells)
    pos = np.array([e.center_m for e in ells]).reshape(-1, 3)
    marg = np.array([result.marginal(a) for a in ids]).reshape(-1, 3, 3)
    xy = [_shadow(c[:2, :2]) for c in marg]
    xz = [_shadow(c[np.ix_([0, 2], [0, 2])]) for c in marg]
    return Map(grid=grid, x_m=grid.x_m, y_m=grid.y_m, z_m=grid.z_m, sigma3_m=grid.sigma3_m,
               anchor_ids=ids, anchors_m=pos,
               xy_axes_m=np.array([a for a, _ in xy]).reshape(-1, 2),
               xy_angle_rad=np.array([t for _, t in xy]),
               xz_axes_m=np.array([a for a, _ in xz]).reshape(-1, 2),
               xz_angle_rad=np.array([t for _, t in xz]), ellipsoids=tuple(ells))


def status(result: TopologyResult, surveyed: bool, worst_sigma3_m: float = float("nan")) -> ResultStatus:
    """The flow's summary of a result."""
    anchors = int(sum(1 for r in result.roles if r == "anchor"))
    ranges = [o for o in result.outliers if o.coord is None]
    return ResultStatus(success=bool(result.success), message=result.message, surveyed=surveyed,
                        anchors=anchors, outliers=len(ranges), worst_sigma3_m=worst_sigma3_m,
                        warnings=tuple(result.warnings))


def residuals(result: TopologyResult, data: RangeData) -> dict[tuple[str, str], float]:
    """Mean residual [m] of every pair of the ranging graph (eq. 15), outliers included."""
    pos = {d: result.positions_m[k] for k, d in enumerate(result.ids)}
    ids = data.device_ids
    sums: dict[tuple[str, str], list[float]] = {}
    for i, j, r in zip(data.from_index, data.to_index, data.range_m):
        a, b = ids[i], ids[j]
        if a not in pos or b not in pos:
            continue
        key = (a, b) if a < b else (b, a)
        s = sums.setdefault(key, [0.0, 0])
        s[0] += float(r) - float(np.linalg.norm(pos[a] - pos[b]))
        s[1] += 1
    return {k: v[0] / v[1] for k, v in sums.items() if v[1]}


# --- files ----------------------------------------------------------------------------------


def result_document(result: TopologyResult) -> dict:
    """The result JSON of INTERFACES (devices, outliers, sigma_uwb_m, warnings, ...)."""
    return result_to_dict(result)


def write_result(path: Path, result: TopologyResult, extra: dict | None = None) -> None:
    doc = result_document(result)
    if extra:
        doc.update(extra)
    write_json(path, doc)


def _anchor_index(result: TopologyResult) -> list[int]:
    return [k for k, r in enumerate(result.roles) if r == "anchor"]


def write_anchors_csv(path: Path, result: TopologyResult) -> None:
    """``id,x,y,z,sigma_x,sigma_y,sigma_z`` [m] of every anchor."""
    rows = []
    for k in _anchor_index(result):
        s = np.sqrt(np.clip(np.diag(result.marginals_m2[k]), 0, None))
        rows.append([result.ids[k], *(format_float(v, 4) for v in result.positions_m[k]),
                     *(format_float(v, 4) for v in s)])
    write_csv(path, ["id", "x", "y", "z", "sigma_x", "sigma_y", "sigma_z"], rows)


def write_anchors_json(path: Path, result: TopologyResult) -> None:
    """The result JSON with the anchors only."""
    doc = result_document(result)
    doc["devices"] = [d for d in doc["devices"] if d["role"] == "anchor"]
    write_json(path, doc)


def write_anchors_lps_yaml(path: Path, result: TopologyResult) -> None:
    """The Loco Positioning System mapping ``ID: {x: .., y: .., z: ..}``."""
    frame = "relative frame" if result.relative else "survey frame"
    idx = _anchor_index(result)
    write_text(path, lps_yaml([result.ids[k] for k in idx], [result.positions_m[k] for k in idx],
                              f"anchor positions [m] from uwbc commission ({frame})"),
               what="LPS YAML output")


def write_heatmap_csv(path: Path, m: Map) -> None:
    """``x,y,sigma3_m`` of every cell, empty where not covered."""
    gx, gy = np.meshgrid(m.x_m, m.y_m)
    rows = ((format_float(x, 4), format_float(y, 4), format_float(s, 5))
            for x, y, s in zip(gx.ravel(), gy.ravel(), m.sigma3_m.ravel()))
    write_csv(path, ["x", "y", "sigma3_m"], rows)


def render_heatmap_png(path: Path, m: Map, relative: bool, renderer) -> None:
    """The heatmap picture through ``renderer`` (app.gui.heatmap_image.render_png)."""
    renderer(path, m.grid, list(m.ellipsoids), relative=relative)
