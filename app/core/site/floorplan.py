"""A floor-plan image placed in the site's frame by two points of known coordinates.

A placement file (JSON) names the image (PNG or JPEG, or a PDF with ``"page"``, 1-based,
rendered at ``"dpi"``, default 150; relative to the file) and two of its pixels with their
coordinates, either given (``"x"``, ``"y"`` in metres) or those of a surveyed anchor
(``"anchor": "A1"``)::

    {"image": "hall.png",
     "points": [{"pixel": [112, 845], "x": 0.0, "y": 0.0},
                {"pixel": [1630, 92], "anchor": "A3"}]}

Two points fix a similarity (scale, rotation, shift) with the image's rows running down
and the site's y up: world = A [u, v] + b, A = [[ar, ai], [ai, -ar]] from the complex
ratio a = (w2 - w1) / (z2 - z1) with z = u - i v, w = x + i y.

A PDF page is turned into a picture by the ``rasterise`` callable :func:`load` is given
(app.workflow.floorplans: poppler's pdftoppm); this module only reads numbers. Before the
survey aligns the anchors, the topology is in the ranges' own (relative) frame:
:func:`in_frame` re-places the plan there through the anchors known in both frames.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from app.core.files.textfiles import read_json
from app.errors import InputError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
PDF_SUFFIX = ".pdf"
#: Resolution a PDF page is rendered at when the placement gives none [dots per inch].
DEFAULT_DPI = 150.0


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


def load(path, anchors: dict | None = None, rasterise=None) -> FloorPlan:
    """Read a placement file; ``anchors`` {id: (x, y, ...)} for points given by anchor.

    ``rasterise(pdf_path, page, dpi) -> png_path`` turns a PDF page into a picture (its
    pixels are those the placement's points name); without it a PDF is refused.
    """
    doc = read_json(path, "floor-plan file")
    src = str(path)
    if not isinstance(doc, dict) or "image" not in doc or "points" not in doc:
        raise InputError(f"{src}: expected {{\"image\": ..., \"points\": [two points]}}")
    image = doc["image"]
    suffixes = IMAGE_SUFFIXES + (PDF_SUFFIX,)
    if not isinstance(image, str) or Path(image).suffix.lower() not in suffixes:
        raise InputError(f"{src}: image: a PNG, JPEG or PDF file name, not {image!r}")
    img = (Path(src).parent / image) if not Path(image).is_absolute() else Path(image)
    if not img.is_file():
        raise InputError(f"{src}: image: {img}: no such file")
    if img.suffix.lower() == PDF_SUFFIX:
        page, dpi = doc.get("page", 1), doc.get("dpi", DEFAULT_DPI)
        if not (isinstance(page, int) and not isinstance(page, bool) and 1 <= page <= 100000):
            raise InputError(f"{src}: page: the PDF page number (1, 2, ...), not {page!r}")
        if not (_num(dpi) and 10 <= dpi <= 1200):
            raise InputError(f"{src}: dpi: a resolution of 10 ... 1200 dots per inch, not {dpi!r}")
        if rasterise is None:
            raise InputError(f"{src}: image: {img}: a PDF page needs poppler's pdftoppm")
        img = Path(rasterise(img, page, float(dpi)))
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


def rigid_xy(src_xy, dst_xy) -> np.ndarray:
    """The rotation (or mirror: the ranges cannot tell one from its image) and shift that
    best put the points ``src_xy`` (k, 2) onto ``dst_xy`` (k, 2), least squares (Kabsch);
    (2, 3): dst = M @ [x, y, 1]. At least two points, not all at one place."""
    src = np.asarray(src_xy, dtype=float).reshape(-1, 2)
    dst = np.asarray(dst_xy, dtype=float).reshape(-1, 2)
    ok = np.all(np.isfinite(src), axis=1) & np.all(np.isfinite(dst), axis=1)
    src, dst = src[ok], dst[ok]
    if len(src) < 2 or np.ptp(src, axis=0).max() < 0.1:
        raise ValueError("at least two points 0.1 m apart are needed in both frames")
    cs, cd = src.mean(0), dst.mean(0)
    u, _, vt = np.linalg.svd((src - cs).T @ (dst - cd))
    r = vt.T @ u.T  # orthogonal Procrustes: the best rotation or mirror, whichever fits
    return np.column_stack([r, cd - r @ cs])


def in_frame(plan: FloorPlan, plan_xy, frame_xy) -> FloorPlan:
    """The plan placed in another frame, given points known in both: ``plan_xy`` (k, 2) in
    the plan's frame (e.g. the aligned anchors) and ``frame_xy`` (k, 2) in the other (the
    same anchors in the relative solve)."""
    m = rigid_xy(plan_xy, frame_xy)
    affine = m[:, :2] @ plan.affine_m
    affine[:, 2] += m[:, 2]
    return FloorPlan(plan.image, affine, plan.source)


def _num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _pair(v) -> bool:
    return isinstance(v, list) and len(v) == 2 and all(_num(x) for x in v)
