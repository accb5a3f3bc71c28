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
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from app.core.uncertainty import heatmap as hm
from app.core.site.flow import ResultStatus
from app.core.files.outputs import write_text
from app.errors import InputError
from app.core.topology.data import RangeData, Survey
from app.core.files.tables import format_float, write_csv
from app.core.topology.pipeline import SolveOptions, TopologyResult, solve_topology
from app.core.topology.result_json import result_to_dict, write_json

Progress = Callable[[float, str], None]


def solve(data: RangeData, survey: Survey | None, *, sigma_uwb_m: float | None = None,
          sigma_ga_m: float = 0.01, progress: Progress | None = None,
          should_stop: Callable[[], bool] | None = None,
          tag_height: tuple[float, float] | None = None,
          device_offsets: bool = False) -> TopologyResult:
    """Anchor and tag-stop positions with covariances (relative without a survey).

    ``tag_height``: (height [m], std [m]) of every tag stop in the survey frame (the tag on
    a tripod), or None. ``device_offsets``: one range offset per device (app.core.topology.offsets)."""
    opts = SolveOptions(sigma_uwb_m=sigma_uwb_m, sigma_ga_m=sigma_ga_m,
                        device_offsets=device_offsets,
                        **({} if tag_height is None else
                           {"tag_height_m": float(tag_height[0]),
                            "tag_height_std_m": float(tag_height[1])}))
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


def natural_key(device_id: str):
    """Sort key putting A2 before A10."""
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", device_id)]


def write_anchors_csv(path: Path, result: TopologyResult, *, inputs=()) -> None:
    """``id,x,y,z,sigma_x,sigma_y,sigma_z,sigma_level`` [m] of every anchor, sorted by id;
    the sigmas are 1-sigma (``sigma_level`` says so on every row). ``inputs``: files the
    output must not be (app.core.files.outputs)."""
    rows = []
    for k in sorted(_anchor_index(result), key=lambda k: natural_key(result.ids[k])):
        s = np.sqrt(np.clip(np.diag(result.marginals_m2[k]), 0, None))
        rows.append([result.ids[k], *(format_float(v, 4) for v in result.positions_m[k]),
                     *(format_float(v, 4) for v in s), "1-sigma"])
    write_csv(path, ["id", "x", "y", "z", "sigma_x", "sigma_y", "sigma_z", "sigma_level"], rows,
              inputs=inputs)


def write_anchors_json(path: Path, result: TopologyResult, *, inputs=()) -> None:
    """The result JSON with the anchors only."""
    doc = result_document(result)
    doc["devices"] = [d for d in doc["devices"] if d["role"] == "anchor"]
    write_json(path, doc, inputs=inputs)


def lps_ids(ids) -> dict[str, int]:
    """Integer anchor ids 0-255 for the Loco Positioning System: the labels themselves when
    every one is already such a number, else 0, 1, ... in id order."""
    ids = list(ids)
    if all(d.isdigit() and int(d) <= 255 for d in ids) and len({int(d) for d in ids}) == len(ids):
        return {d: int(d) for d in ids}
    if len(ids) > 256:
        raise InputError(f"{len(ids)} anchors: the Loco Positioning System numbers at most 256")
    return {d: k for k, d in enumerate(sorted(ids, key=natural_key))}


def lps_ids_path(path) -> Path:
    """Where the LPS numbers' labels go beside the YAML: ``anchors.yaml`` ->
    ``anchors_lps_ids.csv``."""
    p = Path(path)
    return p.with_name(p.stem + "_lps_ids.csv")


def write_anchors_lps_yaml(path: Path, result: TopologyResult, *, inputs=(),
                           source: str = "uwbc commission") -> dict[str, int]:
    """The Loco Positioning System mapping ``N: {x: .., y: .., z: ..}`` with integer anchor
    ids (0-255); returns {label: N} (written alongside by :func:`write_lps_ids_csv`).
    ``source``: the command named in the header comment."""
    frame = "relative frame" if result.relative else "survey frame"
    idx = _anchor_index(result)
    ids = lps_ids([result.ids[k] for k in idx])
    lines = [f"# anchor positions [m] from {source} ({frame}); anchor number: label",
             "# " + ", ".join(f"{n}: {d}" for d, n in sorted(ids.items(), key=lambda t: t[1]))]
    for k in sorted(idx, key=lambda k: ids[result.ids[k]]):
        x, y, z = result.positions_m[k]
        lines.append(f"{ids[result.ids[k]]}: {{x: {x:.4f}, y: {y:.4f}, z: {z:.4f}}}")
    write_text(path, "\n".join(lines) + "\n", inputs=inputs, what="LPS YAML output")
    return ids


def write_lps_ids_csv(path: Path, ids: dict[str, int], *, inputs=()) -> None:
    """``lps_id,label``: which anchor each LPS number is."""
    write_csv(path, ["lps_id", "label"], [[str(n), d] for d, n in sorted(ids.items(),
                                                                          key=lambda t: t[1])],
              inputs=inputs)


def write_heatmap_csv(path: Path, m: Map) -> None:
    """``x,y,sigma3_m`` of every cell, empty where not covered."""
    gx, gy = np.meshgrid(m.x_m, m.y_m)
    rows = ((format_float(x, 4), format_float(y, 4), format_float(s, 5))
            for x, y, s in zip(gx.ravel(), gy.ravel(), m.sigma3_m.ravel()))
    write_csv(path, ["x", "y", "sigma3_m"], rows)


def render_heatmap_png(path: Path, m: Map, relative: bool, renderer) -> None:
    """The heatmap picture through ``renderer`` (app.gui.heatmap_image.render_png)."""
    renderer(path, m.grid, list(m.ellipsoids), relative=relative)
