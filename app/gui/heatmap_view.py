"""The live uncertainty map: eq. 18's 3-sigma horizontal error over the floor.

Cells are coloured with viridis (readable for colour-blind users) on a fixed scale chosen
when the first map arrives, so a map that improves gets visibly darker; cells that see
fewer than 3 anchors are grey ("not covered"), never a colour-scale outlier. Anchors with
their 3-sigma ellipses and the tag stops are drawn on top. A colour bar in metres sits on
the right. Redraws happen on the view's 25 Hz timer from the newest buffers.
"""

from __future__ import annotations

import numpy as np
import pyqtgraph as pg
from PySide6.QtCore import QRectF, QTimer
from PySide6.QtWidgets import QHBoxLayout, QLabel, QVBoxLayout, QWidget

from app.gui.views import ANCHOR_COLOUR, ELLIPSE_COLOUR, REDRAW_MS, STOP_COLOUR, ellipse_points

GREY = np.array([200, 200, 200, 255], dtype=np.uint8)
_LUT = pg.colormap.get("viridis").getLookupTable(nPts=256, alpha=True)


def colours(sigma3_m: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """(ny, nx, 4) uint8 RGBA: viridis from lo to hi [m], grey where not covered (NaN)."""
    v = np.asarray(sigma3_m, dtype=float)
    ok = np.isfinite(v)
    span = max(hi - lo, 1e-9)
    idx = np.clip(((np.where(ok, v, lo) - lo) / span * 255).astype(int), 0, 255)
    rgba = _LUT[idx].astype(np.uint8)
    rgba[~ok] = GREY
    return rgba


class HeatmapView(QWidget):
    """Heatmap with anchors, ellipses and a colour bar (see module docstring)."""

    def set_floor_plan(self, plan) -> None:
        """Show a placed floor plan (app.core.floorplan) under a translucent map."""
        from app.gui.floorplan_view import plan_item

        if self.floor_plan is not None:
            self.plot.removeItem(self.floor_plan)
        self.floor_plan = plan_item(plan)
        self.plot.addItem(self.floor_plan)
        self.image.setOpacity(0.6)

    def __init__(self, parent=None) -> None:
        super().__init__(parent)
        self.plot = pg.PlotWidget()
        self.plot.setAspectLocked(True)
        self.plot.setLabel("bottom", "x [m]")
        self.plot.setLabel("left", "y [m]")
        self.plot.setMenuEnabled(False)
        self.plot.setTitle("Predicted horizontal 3-sigma error of a tag (eq. 18)", size="10pt")
        self.image = pg.ImageItem()
        self.plot.addItem(self.image)
        self.ellipses = pg.PlotDataItem(pen=pg.mkPen(ELLIPSE_COLOUR, width=2.5), connect="finite")
        self.plot.addItem(self.ellipses)
        self.stops = pg.ScatterPlotItem(size=7, pen=pg.mkPen("w"), brush=pg.mkBrush(STOP_COLOUR))
        self.plot.addItem(self.stops)
        self.anchors = pg.ScatterPlotItem(size=10, pen=pg.mkPen("w", width=1.2),
                                          brush=pg.mkBrush(ANCHOR_COLOUR), symbol="t1")
        self.plot.addItem(self.anchors)
        self._labels: list[pg.TextItem] = []
        self.floor_plan = None
        self.bar = pg.PlotWidget()
        self.bar.setFixedWidth(92)
        self.bar.setMouseEnabled(False, False)
        self.bar.hideAxis("bottom")
        self.bar.hideAxis("left")
        self.bar.showAxis("right")
        self.bar.setLabel("right", "3-sigma error [m]")
        self.bar.getAxis("right").enableAutoSIPrefix(False)
        self.bar.setMenuEnabled(False)
        self.bar_image = pg.ImageItem()
        self.bar.addItem(self.bar_image)
        self.caption = QLabel("waiting for the first solve with the survey ...")
        self.caption.setWordWrap(True)
        self.caption.setObjectName("caption")
        row = QHBoxLayout()
        row.addWidget(self.plot, 1)
        bar_col = QVBoxLayout()
        bar_col.addWidget(self.bar, 1)
        grey = QLabel("grey: not covered\n(< 3 anchors)")
        grey.setObjectName("small")
        bar_col.addWidget(grey)
        row.addLayout(bar_col)
        lay = QVBoxLayout(self)
        lay.setContentsMargins(0, 0, 0, 0)
        lay.addLayout(row, 1)
        lay.addWidget(self.caption)
        self.scale: tuple[float, float] | None = None
        self.map = None
        self.stop_xy = np.zeros((0, 2))
        self.updates = 0
        self.redraws = 0
        self._dirty = False
        self.timer = QTimer(self)
        self.timer.setInterval(REDRAW_MS)
        self.timer.timeout.connect(self._tick)
        self.timer.start()

    def set_map(self, m, stops_m=None, note: str = "") -> None:
        """A new map (app.workflow.solver.Map); drawn on the next timer tick."""
        self.map = m
        self.note = note
        if stops_m is not None:
            self.stop_xy = np.asarray(stops_m, dtype=float).reshape(-1, 3)[:, :2]
        if self.scale is None and m is not None:
            v = m.sigma3_m[np.isfinite(m.sigma3_m)]
            if v.size:
                lo, hi = float(v.min()), float(v.max())
                self.scale = (lo * 0.9, hi * 1.25 if hi > lo else lo * 1.5 + 1e-3)
        self.updates += 1
        self._dirty = True

    def _tick(self) -> None:
        if self._dirty:
            self._dirty = False
            self.redraws += 1
            self._redraw()

    def stop(self) -> None:
        self.timer.stop()

    def _redraw(self) -> None:
        m = self.map
        if m is None:
            return
        lo, hi = self.scale or (0.0, 1.0)
        rgba = colours(m.sigma3_m, lo, hi)
        self.image.setImage(np.transpose(rgba, (1, 0, 2)), levels=None, autoLevels=False)
        dx = float(m.x_m[1] - m.x_m[0]) if m.x_m.size > 1 else 1.0
        dy = float(m.y_m[1] - m.y_m[0]) if m.y_m.size > 1 else 1.0
        self.image.setRect(QRectF(float(m.x_m[0]) - dx / 2, float(m.y_m[0]) - dy / 2,
                                  dx * m.x_m.size, dy * m.y_m.size))
        a = m.anchors_m
        self.anchors.setData(a[:, 0], a[:, 1])
        self.stops.setData(self.stop_xy[:, 0], self.stop_xy[:, 1])
        big = float(m.xy_axes_m.max()) if m.xy_axes_m.size else 0.0
        scale = max(1.0, round(0.6 / big)) if big > 0 else 1.0
        pts = []
        for c, ax, ang in zip(a, m.xy_axes_m, m.xy_angle_rad):
            pts += [ellipse_points(c, ax, ang, scale=scale), np.full((1, 2), np.nan)]
        arr = np.vstack(pts) if pts else np.zeros((0, 2))
        self.ellipses.setData(arr[:, 0], arr[:, 1])
        for t in self._labels:
            self.plot.removeItem(t)
        self._labels = []
        for name, (x, y, _) in zip(m.anchor_ids, a):
            t = pg.TextItem(name, color="w", anchor=(-0.2, 1.2), fill=pg.mkBrush(ANCHOR_COLOUR))
            t.setPos(float(x), float(y))
            self.plot.addItem(t)
            self._labels.append(t)
        grad = np.linspace(lo, hi, 256)[None, :]
        self.bar_image.setImage(np.transpose(colours(grad, lo, hi), (1, 0, 2)), autoLevels=False)
        self.bar_image.setRect(QRectF(0, lo, 1, hi - lo))
        self.bar.setYRange(lo, hi, padding=0)
        self.bar.setXRange(0, 1, padding=0)
        worst = m.worst_sigma3_m
        best = float(np.nanmin(m.sigma3_m)) if np.isfinite(m.sigma3_m).any() else float("nan")
        self.caption.setText(
            f"At tag height z = {m.z_m:.2f} m: 3-sigma {best * 100:.1f} to {worst * 100:.1f} cm "
            f"over {100 * m.covered:.0f} % of the floor. Brighter = less accurate: add an "
            f"anchor there or record more tag stops. Ellipses: anchor 3-sigma, drawn "
            f"{scale:g}x enlarged. {self.note}")
