"""The floor plan under a plot in the site's frame (app.core.site.floorplan placement)."""

from __future__ import annotations

import numpy as np
import pyqtgraph as pg

from app.gui import pgfix  # noqa: F401  (pyqtgraph issue 472)
from PySide6.QtGui import QImage, QTransform

from app.errors import InputError


def plan_item(plan) -> pg.ImageItem:
    """An ImageItem of the plan's picture, placed by its affine (pixel -> metres)."""
    img = QImage(str(plan.image))
    if img.isNull():
        raise InputError(f"{plan.image}: cannot read the floor-plan image (PNG or JPEG)")
    arr = pg.imageToArray(img.convertToFormat(QImage.Format.Format_ARGB32), copy=True,
                          transpose=True)  # (width, height, 4): column-major like our images
    item = pg.ImageItem(np.ascontiguousarray(arr))
    a = plan.affine_m
    # pixel (u, v) -> (x, y) = A (u, v) + b
    item.setTransform(QTransform(a[0, 0], a[1, 0], a[0, 1], a[1, 1], a[0, 2], a[1, 2]))
    item.setZValue(-10)
    return item
