"""A floor-plan image placed in the site's frame by two points of known coordinates.

A placement file (JSON) names the image (PNG or JPEG, relative to the file) and two of its
pixels with their coordinates, either given (``"x"``, ``"y"`` in metres) or those of a
surveyed anchor (``"anchor": "A1"``)::

    {"image": "hall.png",
     "points": [{"pixel": [112, 845], "x": 0.0, "y": 0.0},
                {"pixel": [1630, 92], "anchor": "A3"}]}

Two points fix a similarity (scale, rotation, shift) with the image's rows running down
and the site's y up: world = A [u, v] + b, A = [[ar, ai], [ai, -ar]] from the complex
ratio a = (w2 - w1) / (z2 - z1) with z = u - i v, w = x + i y.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from app.core.textfiles import read_json
from app.errors import InputError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


@dataclass(frozen=True, eq=False)
class FloorPlan:
    """The image path and its placement: affine_m (2, 3), world = affine @ [u, v, 1]."""

    image: str
    affine_m: np.ndarray
    source: str = "<floor plan>"

    @property
    def metres_per_pixel(self) -> float:
        return float(math.hypot(self.affine_m[0, 0], self.affine_m[1, 0]))

    def to_world(self, pixels) -> np.ndarray:
        """(k, 2) pixels -> (k, 2) site coordinates [m]."""
        p = np.asarray(pixels, dtype=float).reshape(-1, 2)
        return p @ self.affine_m[:, :2].T + self.affine_m[:, 2]


def place(pixels, world_m, *, image: str = "", source: str = "<floor plan>") -> FloorPlan:
    """The placement from two pixels (2, 2) and their site coordinates (2, 2) [m]."""
    px = np.asarray(pixels, dtype=float).reshape(2, 2)
    w = np.asarray(world_m, dtype=float).reshape(2, 2)
    z = px[:, 0] - 1j * px[:, 1]
    ww = w[:, 0] + 1j * w[:, 1]
    if abs(z[1] - z[0]) < 1.0:
        raise InputError(f"{source}: the two pixels are the same; pick two points far apart")
    if abs(ww[1] - ww[0]) < 0.1:
        raise InputError(f"{source}: the two points' coordinates are less than 0.1 m apart")
    a = (ww[1] - ww[0]) / (z[1] - z[0])
    b = ww[0] - a * z[0]
    affine = np.array([[a.real, a.imag, b.real], [a.imag, -a.real, b.imag]])
    return FloorPlan(image, affine, source)


def load(path, anchors: dict | None = None) -> FloorPlan:
    """Read a placement file; ``anchors`` {id: (x, y, ...)} for points given by anchor."""
    doc = read_json(path, "floor-plan file")
    src = str(path)
    if not isinstance(doc, dict) or "image" not in doc or "points" not in doc:
        raise InputError(f"{src}: expected {{\"image\": ..., \"points\": [two points]}}")
    image = doc["image"]
    if not isinstance(image, str) or Path(image).suffix.lower() not in IMAGE_SUFFIXES:
        raise InputError(f"{src}: image: a PNG or JPEG file name, not {image!r}")
    img = (Path(src).parent / image) if not Path(image).is_absolute() else Path(image)
    if not img.is_file():
        raise InputError(f"{src}: image: {img}: no such file")
    pts = doc["points"]
    if not isinstance(pts, list) or len(pts) != 2:
        raise InputError(f"{src}: points: exactly two points are needed")
    pixels, world = [], []
    for k, p in enumerate(pts):
        where = f"{src}: points[{k}]"
        if not isinstance(p, dict) or not _pair(p.get("pixel")):
            raise InputError(f"{where}: pixel: expected [column, row] of the image")
        pixels.append([float(v) for v in p["pixel"]])
        if "anchor" in p:
            a = p["anchor"]
            if not anchors or a not in anchors or not all(math.isfinite(v) for v in anchors[a][:2]):
                raise InputError(f"{where}: anchor {a!r} has no surveyed x and y")
            world.append([float(v) for v in anchors[a][:2]])
        elif _num(p.get("x")) and _num(p.get("y")):
            world.append([float(p["x"]), float(p["y"])])
        else:
            raise InputError(f"{where}: give x and y in metres, or an anchor id")
    return place(pixels, world, image=str(img), source=src)


def _num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _pair(v) -> bool:
    return isinstance(v, list) and len(v) == 2 and all(_num(x) for x in v)
