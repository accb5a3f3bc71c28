"""PNG of a localization-uncertainty map (``uwbc heatmap -o OUT.png``), drawn with QPainter.

Colour map with a labelled colour bar in metres, axes in metres, anchors with their ids and
3-sigma ellipses (xy shadow, near black on a white halo as in the wizard, enlarged by a
stated factor when they would be too small to see), cells that see fewer than 3 anchors in
neutral grey.
"""

from __future__ import annotations

import math

import numpy as np
from PySide6.QtCore import QBuffer, QByteArray, QIODevice, QPointF, QRectF, Qt
from PySide6.QtGui import (QBrush, QColor, QFont, QGuiApplication, QImage, QPainter, QPen,
                           QTransform)

from app.core.files.outputs import check_output, write_bytes
from app.errors import InputError

# viridis at 9 points (perceptually uniform, readable for colour-blind users)
_CMAP = np.array([
    [68, 1, 84], [71, 44, 122], [59, 81, 139], [44, 113, 142], [33, 144, 141],
    [39, 173, 129], [92, 200, 99], [170, 220, 50], [253, 231, 37]], dtype=float)
_GREY = (200, 200, 200)
_app = None


def _ensure_app() -> None:
    global _app
    if QGuiApplication.instance() is None:
        _app = QGuiApplication([])


def _colours(v: np.ndarray) -> np.ndarray:
    """(..., 3) RGB for values in 0..1."""
    x = np.clip(v, 0.0, 1.0) * (len(_CMAP) - 1)
    i = np.minimum(np.floor(x).astype(int), len(_CMAP) - 2)
    f = (x - i)[..., None]
    return _CMAP[i] * (1 - f) + _CMAP[i + 1] * f


def _nice_ticks(lo: float, hi: float, target: int = 6) -> list[float]:
    span = max(hi - lo, 1e-9)
    raw = span / target
    mag = 10 ** math.floor(math.log10(raw))
    step = next(f * mag for f in (1, 2, 2.5, 5, 10) if raw <= f * mag)
    start = math.ceil(lo / step - 1e-9) * step
    ticks = []
    t = start
    while t <= hi + 1e-9 * span:
        ticks.append(round(t, 10))
        t += step
    return ticks


def _draw_plan(p: QPainter, plan, clip: QRectF, left, top, x0, y1, scale) -> None:
    """The floor plan's pixels through its placement onto the map's pixels."""
    img = QImage(str(plan.image))
    if img.isNull():
        raise InputError(f"{plan.image}: cannot read the floor-plan image (PNG or JPEG)")
    a = plan.affine_m
    # map pixel = (left + (x - x0) s, top + (y1 - y) s), (x, y) = A (u, v) + b
    t = QTransform(a[0, 0] * scale, -a[1, 0] * scale, a[0, 1] * scale, -a[1, 1] * scale,
                   left + (a[0, 2] - x0) * scale, top + (y1 - a[1, 2]) * scale)
    p.save()
    p.setClipRect(clip)
    p.setTransform(t)
    p.drawImage(0, 0, img)
    p.restore()


def render_png(path, grid, ellipses, relative: bool = False, width_px: int = 1100,
               plan=None) -> None:
    """Draw ``grid`` (app.core.uncertainty.heatmap.HeatmapGrid) and anchor ``ellipses`` into ``path``;
    ``plan`` (app.core.site.floorplan.FloorPlan) is drawn under a translucent map."""
    _ensure_app()
    s3 = grid.sigma3_m
    ny, nx = s3.shape
    step = grid.step_m
    x0, x1 = grid.x_m[0] - step / 2, grid.x_m[-1] + step / 2
    y0, y1 = grid.y_m[0] - step / 2, grid.y_m[-1] + step / 2
    left, right, top, bottom = 80, 170, 70, 60
    plot_w = width_px - left - right
    scale = plot_w / (x1 - x0)
    plot_h = max(int(round((y1 - y0) * scale)), 50)
    height_px = top + plot_h + bottom
    img = QImage(width_px, height_px, QImage.Format.Format_RGB32)
    img.fill(QColor(255, 255, 255))
    covered = np.isfinite(s3)
    if covered.any():
        vmin = float(np.nanmin(s3))
        # a few near-singular cells (three anchors almost in line) must not wash out the map
        vmax = min(float(np.nanpercentile(s3, 98)), 4.0 * float(np.nanmedian(s3)))
        clipped = float(np.nanmax(s3)) > vmax * 1.0001
        if vmax <= vmin:
            vmax = vmin + max(1e-3, 0.05 * vmin)
    else:
        vmin, vmax, clipped = 0.0, 1.0, False
    rgb = _colours((np.nan_to_num(s3, nan=vmin) - vmin) / (vmax - vmin))
    rgb[~covered] = _GREY
    rgb = rgb[::-1].astype(np.uint32)                      # image rows run downwards
    argb = (0xFF << 24) | (rgb[..., 0] << 16) | (rgb[..., 1] << 8) | rgb[..., 2]
    buf = np.ascontiguousarray(argb.astype(np.uint32))
    cells = QImage(buf.data, nx, ny, 4 * nx, QImage.Format.Format_RGB32)

    def px(x: float, y: float) -> QPointF:
        return QPointF(left + (x - x0) * scale, top + (y1 - y) * scale)

    p = QPainter(img)
    p.setRenderHint(QPainter.RenderHint.Antialiasing, True)
    if plan is not None:
        _draw_plan(p, plan, QRectF(left, top, plot_w, plot_h), left, top, x0, y1, scale)
        p.setOpacity(0.55)
    p.drawImage(QRectF(left, top, plot_w, plot_h), cells)
    p.setOpacity(1.0)
    font = QFont("DejaVu Sans", 10)
    p.setFont(font)
    p.setPen(QPen(QColor(0, 0, 0), 1))
    p.drawRect(QRectF(left, top, plot_w, plot_h))
    # axes
    for t in _nice_ticks(x0, x1):
        q = px(t, y0)
        p.drawLine(q, QPointF(q.x(), q.y() + 5))
        p.drawText(QRectF(q.x() - 30, q.y() + 6, 60, 16), Qt.AlignmentFlag.AlignCenter, f"{t:g}")
    for t in _nice_ticks(y0, y1):
        q = px(x0, t)
        p.drawLine(q, QPointF(q.x() - 5, q.y()))
        p.drawText(QRectF(q.x() - 60, q.y() - 8, 52, 16),
                   Qt.AlignmentFlag.AlignRight | Qt.AlignmentFlag.AlignVCenter, f"{t:g}")
    p.drawText(QRectF(left, top + plot_h + 26, plot_w, 18), Qt.AlignmentFlag.AlignCenter, "x [m]")
    p.save()
    p.translate(22, top + plot_h / 2)
    p.rotate(-90)
    p.drawText(QRectF(-60, -9, 120, 18), Qt.AlignmentFlag.AlignCenter, "y [m]")
    p.restore()
    # anchors and their 3-sigma ellipses (shadow on the xy plane)
    biggest = max((e.xy_semi_axes_m[0] for e in ellipses), default=0.0)
    enlarge = 1.0
    want = 0.02 * (x1 - x0)
    if 0 < biggest < want:
        raw = want / biggest
        enlarge = next(f for f in (1, 2, 5, 10, 20, 50, 100, 200, 500, 1000) if f >= raw * 0.5)
    for e in ellipses:
        c = px(e.center_m[0], e.center_m[1])
        a, b = e.xy_semi_axes_m * enlarge * scale
        p.save()
        p.translate(c)
        p.rotate(-math.degrees(e.xy_angle_rad))
        p.setPen(QPen(QColor(255, 255, 255), 3))
        p.setBrush(Qt.BrushStyle.NoBrush)
        p.drawEllipse(QPointF(0, 0), max(a, 1.0), max(b, 1.0))
        p.setPen(QPen(QColor(33, 33, 33), 1.6))  # as in the wizard: never the outliers' red
        p.drawEllipse(QPointF(0, 0), max(a, 1.0), max(b, 1.0))
        p.restore()
        p.setPen(QPen(QColor(0, 0, 0), 1.2))
        p.setBrush(QBrush(QColor(255, 255, 255)))
        p.drawEllipse(c, 4.0, 4.0)
        label = QRectF(c.x() + 6, c.y() - 20, 80, 16)
        p.setPen(QPen(QColor(255, 255, 255), 1))
        for dx, dy in ((-1, 0), (1, 0), (0, -1), (0, 1)):
            p.drawText(label.translated(dx, dy), Qt.AlignmentFlag.AlignLeft, e.id)
        p.setPen(QPen(QColor(0, 0, 0), 1))
        p.drawText(label, Qt.AlignmentFlag.AlignLeft, e.id)
    # title
    p.setFont(QFont("DejaVu Sans", 12, QFont.Weight.Bold))
    frame = " (relative frame)" if relative else ""
    p.drawText(QRectF(left, 12, plot_w + right - 10, 22), Qt.AlignmentFlag.AlignLeft,
               f"Horizontal localization uncertainty (3 sigma) at z = {grid.z_m:.2f} m{frame}")
    p.setFont(font)
    note = (f"anchor 3-sigma ellipses drawn {enlarge:g}x enlarged" if enlarge > 1
            else "anchor 3-sigma ellipses to scale")
    p.drawText(QRectF(left, 36, plot_w, 18), Qt.AlignmentFlag.AlignLeft,
               f"{note}; radio range {grid.radio_range_m:.1f} m; grid step {step:g} m")
    # colour bar
    bx, bw = left + plot_w + 30, 22
    bh = min(plot_h, 360)
    bar = np.linspace(1.0, 0.0, int(bh))[:, None]
    brgb = _colours(np.repeat(bar, 1, axis=1)).astype(np.uint32)
    bargb = np.ascontiguousarray(((0xFF << 24) | (brgb[..., 0] << 16) | (brgb[..., 1] << 8)
                                  | brgb[..., 2]).astype(np.uint32))
    bimg = QImage(bargb.data, 1, int(bh), 4, QImage.Format.Format_RGB32)
    p.drawImage(QRectF(bx, top, bw, bh), bimg)
    p.setBrush(Qt.BrushStyle.NoBrush)
    p.drawRect(QRectF(bx, top, bw, bh))
    for t in _nice_ticks(vmin, vmax, 5):
        if vmin <= t <= vmax:
            yy = top + bh * (1 - (t - vmin) / (vmax - vmin))
            p.drawLine(QPointF(bx + bw, yy), QPointF(bx + bw + 4, yy))
            p.drawText(QRectF(bx + bw + 6, yy - 8, 70, 16), Qt.AlignmentFlag.AlignLeft, f"{t:.3g} m")
    if clipped:
        p.drawText(QRectF(bx - 10, top - 18, 120, 16), Qt.AlignmentFlag.AlignLeft,
                   f">= {vmax:.3g} m")
    p.save()
    p.translate(bx - 8, top + bh / 2)
    p.rotate(-90)
    p.drawText(QRectF(-bh / 2, -9, bh, 18), Qt.AlignmentFlag.AlignCenter, "3-sigma error [m]")
    p.restore()
    gy = top + bh + 20
    p.setBrush(QBrush(QColor(*_GREY)))
    p.drawRect(QRectF(bx, gy, bw, 14))
    p.drawText(QRectF(bx + bw + 6, gy - 2, 120, 36), Qt.AlignmentFlag.AlignLeft,
               "not covered\n(< 3 anchors)")
    p.end()
    out = check_output(path, what="PNG image")
    # Encoded in memory, then written by the atomic writer: a full disk keeps the old PNG.
    data = QByteArray()
    buf = QBuffer(data)
    buf.open(QIODevice.OpenModeFlag.WriteOnly)
    ok = img.save(buf, "PNG")
    buf.close()
    if not ok:
        raise InputError(f"{out}: cannot encode the PNG image")
    write_bytes(out, bytes(data), what="PNG image")
