"""The LIAS CUHK-SZ planar UWB static data set as ranges for ``solve_topology``.

Static/README.md (2022/8/14): 8 anchors surveyed in a hall about 10 x 6 x 4 m (all at
z ~ 1.04 m), a trolley with 3 tags (lever arms in the trolley frame) parked at 5 poses;
files ``UWB_static_exp_8_14_pos{k}_deg_0.csv.gz`` hold ~10 500 rows of ``time, a0-t0, ...,
a7-t2`` ranges in metres. Each (pose, tag) is one tag stop ``T<tag>@P<pose>`` (a stop of the device ``T<tag>``); anchors are
``A0``..``A7``. Only anchor-to-tag ranges exist (a bipartite ranging graph).
"""

from __future__ import annotations

import gzip
from pathlib import Path

import numpy as np

from app.core.topology.data import RangeData, Survey

ANCHORS_M = np.array([
    [-3.4203, 3.0053, 1.0442], [0.0016, 3.0110, 1.0446], [3.6056, 2.9795, 1.0463],
    [3.6011, -0.0008, 1.0422], [3.5674, -3.0087, 1.0443], [-0.0072, -2.9652, 1.0444],
    [-3.4673, -2.9587, 1.0445], [-3.4858, -0.0098, 1.0457]])
#: Tag lever arms in the trolley frame [m] (README, 2022/8/14).
LEVER_M = np.array([[-0.0689, -0.1423, 0.0011], [-0.0750, 0.1402, 0.0016],
                    [0.2034, 0.1451, -0.0008]])
#: Trolley pose (yaw [deg], x, y [m]) of the deg_0 file of each position.
POSES = [(-0.019, -1.9298, -1.2368), (0.0230, 1.7393, -1.2132), (1.375, 1.7362, 1.2086),
         (0.322, -1.8708, 1.1814), (0.233, -0.0475, -0.0122)]
#: The surveyed corner anchors used for the alignment; the other 4 are checked against
#: the README.
SURVEYED = ("A0", "A2", "A4", "A6")


def folder(realdata: Path) -> Path:
    return Path(realdata) / "lias-cuhksz-planar-uwb" / "Static" / "8.14"


def load(realdata: Path, every: int = 50) -> RangeData:
    """Ranges of the 5 static poses x 3 tags, every ``every``-th row (rows with a missing
    range skipped per link)."""
    f_ids, t_ids, r = [], [], []
    for k in range(5):
        path = folder(realdata) / f"UWB_static_exp_8_14_pos{k + 1}_deg_0.csv.gz"
        with gzip.open(path, "rt", encoding="utf-8") as fh:
            rows = [line.rstrip("\n").split(",") for line in fh if line.strip()]
        start = 1 if not rows[0][1].replace(".", "", 1).isdigit() else 0
        data = rows[start::every]
        for a in range(8):
            for t in range(3):
                col = 1 + 3 * a + t
                for row in data:
                    cell = row[col].strip() if col < len(row) else ""
                    try:
                        v = float(cell)
                    except ValueError:
                        continue
                    if np.isfinite(v) and v > 0:
                        f_ids.append(f"A{a}")
                        t_ids.append(f"T{t}@P{k + 1}")
                        r.append(v)
    return RangeData.from_rows(f_ids, t_ids, r, source=str(folder(realdata)))


def survey(std_m: float = 0.005, heights_too: bool = False) -> Survey:
    """The 4 corner anchors with x, y, z (and, with ``heights_too``, the heights of the
    other 4 as a height-only survey)."""
    ids, xyz = [], []
    for a in range(8):
        name = f"A{a}"
        if name in SURVEYED:
            ids.append(name)
            xyz.append(ANCHORS_M[a])
        elif heights_too:
            ids.append(name)
            xyz.append([np.nan, np.nan, ANCHORS_M[a, 2]])
    return Survey.from_rows(ids, np.array(xyz), np.full(len(ids), std_m),
                            source="LIAS Static/README.md")


def tag_truth_xy() -> dict[str, np.ndarray]:
    """True xy of every tag stop from the trolley poses and lever arms."""
    out = {}
    for k, (yaw, x, y) in enumerate(POSES):
        c, s = np.cos(np.radians(yaw)), np.sin(np.radians(yaw))
        rot = np.array([[c, -s], [s, c]])
        for t in range(3):
            out[f"T{t}@P{k + 1}"] = np.array([x, y]) + rot @ LEVER_M[t, :2]
    return out
