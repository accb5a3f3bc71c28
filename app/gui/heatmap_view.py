"""The live uncertainty map: eq. 18's 3-sigma horizontal error over the floor.

Cells are coloured with viridis (readable for colour-blind users) on a scale chosen afresh
for every map (from its smallest value to its 98th percentile, at most 4x its median, so a
few near-singular cells do not wash the map out; the colour bar says when the top is
clipped); cells that see fewer than 3 anchors are grey ("not covered"), never a
colour-scale outlier. Anchors with their 3-sigma ellipses (near black on a white halo,
enlarged by a stated factor, with a scale bar) and the numbered tag stops are drawn on
top; the legend sits under the map. Redraws happen on the view's 25 Hz timer from the
newest buffers.
"""

from __future__ import annotations

import numpy as np
import pyqtgraph as pg

from app.gui import pgfix  # noqa: F401  (pyqtgraph issue 472)
from PySide6.QtCore import QRectF, QTimer
from PySide6.QtWidgets import QHBoxLayout, QLabel, QVBoxLayout, QWidget

from app.gui.plot_labels import (EllipseScaleBar, Labels, fit_legend, legend_below, place_labels,
                                 set_legend_text)
from app.gui.turns import TURNS
from app.gui.views import (ANCHOR_COLOUR, ELLIPSE_COLOUR, REDRAW_MS, STOP_COLOUR, ellipse_polyline,
                           TurnPlotWidget, enlargement, extent, follow_data, stop_names)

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


def colour_scale(sigma3_m: np.ndarray) -> tuple[float, float, bool]:
    """(lo, hi, clipped) [m] of one map's colour scale (see module docstring)."""
    v = np.asarray(sigma3_m, dtype=float)
    v = v[np.isfinite(v)]
    if not v.size:
        return 0.0, 1.0, False
    lo = float(v.min())
    hi = min(float(np.percentile(v, 98)), 4.0 * float(np.median(v)))
    if hi <= lo:
        hi = lo + max(1e-3, 0.05 * lo)
    return lo, hi, bool(float(v.max()) > hi * 1.0001)


class HeatmapView(QWidget):
    """Heatmap with anchors, ellipses and a colour bar (see module docstring)."""

    def set_floor_plan(self, plan) -> None:
        """Show a placed floor plan (app.core.site.floorplan) under a translucent map."""
        from app.gui.floorplan_view import plan_item

        if self.floor_plan is not None:
            self.plot.removeItem(self.floor_plan)
        self.floor_plan = plan_item(plan)
        self.plot.addItem(self.floor_plan)
        self.image.setOpacity(0.6)

    def __init__(self, parent=None) -> None:
        super().__init__(parent)
        self.plot = TurnPlotWidget()
        self.plot.setAspectLocked(True)
        self.plot.setLabel("bottom", "x [m]")
        self.plot.setLabel("left", "y [m]")
        for side in ("bottom", "left"):
            self.plot.getAxis(side).enableAutoSIPrefix(False)
        self.plot.setMenuEnabled(False)
        self.plot.setTitle("Predicted 3-sigma error of a tag (eq. 18)", size="10pt")
        pi = self.plot.getPlotItem()
        self.legend = legend_below(pi)
        self.image = pg.ImageItem()
        self.plot.addItem(self.image)
        self.halo = pg.PlotDataItem(pen=pg.mkPen("w", width=4.5), connect="finite")
        self.plot.addItem(self.halo)
        self.ellipses = pg.PlotDataItem(pen=pg.mkPen(ELLIPSE_COLOUR, width=2), connect="finite",
                                        name="anchor 3-sigma ellipse")
        self.plot.addItem(self.ellipses)
        self.stops = pg.ScatterPlotItem(size=7, pen=pg.mkPen("w"), brush=pg.mkBrush(STOP_COLOUR),
                                        name="tag stop (number)")
        self.plot.addItem(self.stops)
        self.anchors = pg.ScatterPlotItem(size=10, pen=pg.mkPen("w", width=1.2),
                                          brush=pg.mkBrush(ANCHOR_COLOUR), symbol="t1", name="anchor")
        self.plot.addItem(self.anchors)
        self._grey = pg.ScatterPlotItem(symbol="s", size=10, pen=pg.mkPen("#9e9e9e"),
                                        brush=pg.mkBrush(*GREY[:3]))
        self.legend.addItem(self._grey, "grey: fewer than 3 anchors")
        self.anchor_labels = Labels(pi, "w", fill=pg.mkBrush(ANCHOR_COLOUR))
        self.stop_labels = Labels(pi, STOP_COLOUR, point_size=8, bold=False)
        self.scale_bar = EllipseScaleBar(pi)
        self.floor_plan = None
        self.bar = TurnPlotWidget()
        self.bar.setFixedWidth(96)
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
        row.addWidget(self.bar)
        lay = QVBoxLayout(self)
        lay.setContentsMargins(0, 0, 0, 0)
        lay.addLayout(row, 1)
        lay.addWidget(self.caption)
        self.scale: tuple[float, float] | None = None
        self.clipped = False
        self.ellipse_scale = 1.0
        self.map = None
        self.note = ""
        self.stop_xy = np.zeros((0, 2))
        self.stop_ids: tuple[str, ...] | None = None
        self.updates = 0
        self.redraws = 0
        self._dirty = False
        self._relabel = False
        self._recaption = False
        vb = pi.getViewBox()
        vb.sigResized.connect(self._needs_labels)
        vb.sigRangeChanged.connect(self._needs_labels)
        self.timer = QTimer(self)
        self.timer.setInterval(REDRAW_MS)
        self.timer.timeout.connect(self._tick)
        self.timer.start()

    def set_map(self, m, stops_m=None, note: str = "", stop_ids=None) -> None:
        """A new map (app.workflow.solver.Map); drawn on the next timer tick with a colour
        scale of its own."""
        self.map = m
        self.note = note
        if stops_m is not None:
            self.stop_xy = np.asarray(stops_m, dtype=float).reshape(-1, 3)[:, :2]
            self.stop_ids = tuple(stop_ids) if stop_ids is not None else None
        if m is not None:
            lo, hi, self.clipped = colour_scale(m.sigma3_m)
            self.scale = (lo, hi)
        self.updates += 1
        self._dirty = True

    def _needs_labels(self, *args) -> None:
        self._relabel = True

    def _tick(self) -> None:
        # one step per turn, each followed by Qt's repaint before the next: the data, then
        # the caption (its new text can re-lay the page out), then the labels
        busy = self._dirty or self._recaption or (self._relabel and self.map is not None)
        if not busy or not TURNS.take(self):
            return  # nothing to do, or another view is at work in this pass
        if self._dirty:
            self._dirty = False
            self.redraws += 1
            self._redraw()
            self._recaption = self._relabel = True
        elif self._recaption:
            self._recaption = False
            self._caption(self._caption_text())
        else:
            self._relabel = False
            fit_legend(self.legend, self.plot.getViewBox().width())
            self.scale_bar.update_bar()
            place_labels(self.plot.getPlotItem(), [self.anchor_labels, self.stop_labels])

    def stop(self) -> None:
        self.timer.stop()

    def settled(self) -> bool:
        """Nothing left to draw or to label (a redraw, resize or zoom is pending otherwise)."""
        return not self._dirty and not self._relabel and not self._recaption

    def text_items(self) -> list[pg.TextItem]:
        """The labels on the map now (for the readability checks)."""
        return self.anchor_labels.items + self.stop_labels.items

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
        self.anchor_labels.set(m.anchor_ids, a[:, :2])
        self.stop_labels.set(stop_names(self.stop_ids, len(self.stop_xy)), self.stop_xy)
        big = float(m.xy_axes_m.max()) if m.xy_axes_m.size else 0.0
        self.ellipse_scale = scale = enlargement(big, extent(np.column_stack(
            [m.x_m[[0, -1]], m.y_m[[0, -1]]])))
        arr = ellipse_polyline(a[:, :2], m.xy_axes_m, m.xy_angle_rad, scale)
        self.halo.setData(arr[:, 0], arr[:, 1])
        self.ellipses.setData(arr[:, 0], arr[:, 1])
        set_legend_text(self.legend, self.ellipses, "anchor 3-sigma ellipse" if scale <= 1
                        else f"anchor 3-sigma ellipse, {scale:g}x enlarged")
        self.scale_bar.set_scale(scale, big)
        follow_data(self.plot.getViewBox(), [self.image, self.anchors, self.ellipses], padding=0.04)
        grad = np.linspace(lo, hi, 256)[None, :]
        self.bar_image.setImage(np.transpose(colours(grad, lo, hi), (1, 0, 2)), autoLevels=False)
        self.bar_image.setRect(QRectF(0, lo, 1, hi - lo))
        if self.bar.getViewBox().viewRange() != [[0.0, 1.0], [lo, hi]]:
            self.bar.setRange(xRange=(0, 1), yRange=(lo, hi), padding=0)

    def _caption_text(self) -> str:
        m = self.map
        if m is None:
            return self.caption.text()
        lo, hi = self.scale or (0.0, 1.0)
        worst = m.worst_sigma3_m
        best = float(np.nanmin(m.sigma3_m)) if np.isfinite(m.sigma3_m).any() else float("nan")
        return (f"At tag height z = {m.z_m:.2f} m: 3-sigma {best:.3f} to {worst:.3f} m over "
                f"{100 * m.covered:.0f} % of the floor. Brighter = less accurate: add an anchor "
                "there or record more tag stops."
                + (f" The brightest colour means {hi:.3f} m or more." if self.clipped else "")
                + f" {self.note}")

    def _caption(self, text: str) -> None:
        """The words under the map; its height only grows (a caption one line shorter would
        re-lay the page out and repaint every view at the next solve)."""
        if text == self.caption.text():
            return
        self.caption.setText(text)
        width = self.caption.width()
        need = self.caption.heightForWidth(width) if self.caption.isVisible() and width > 200 else -1
        if need > self.caption.minimumHeight():
            self.caption.setMinimumHeight(need)
