"""2-D pictures of the site with pyqtgraph: the floor plan (x-y) and the elevation (x-z).

Both draw from numpy buffers on a ~25 Hz QTimer: callers hand over new arrays with
``set_*`` (cheap, any rate) and the view redraws on its next tick if something changed.
The floor plan shows anchors, tag stops, the ranging graph coloured by residual (eq. 15)
and the anchors' 3-sigma ellipses (the xy shadows of the ellipsoids of paper Fig. 8).

Readability rules shared by every view (app.gui.plot_labels): anchors and tag stops are
labelled, labels never cover each other, the legend sits under the plot (never on the
data), lengths are in metres, outliers have one colour (red) that nothing else uses, and
ellipses drawn enlarged carry their factor in the legend and a scale bar.
"""

from __future__ import annotations

import math

import numpy as np
import pyqtgraph as pg

from app.gui import pgfix  # noqa: F401  (pyqtgraph issue 472)
from PySide6.QtCore import QTimer

from app.gui.plot_labels import (EllipseScaleBar, Labels, fit_legend, legend_below, place_labels,
                                 set_legend_text)
from app.gui.turns import TURNS, PaintsInTurns

REDRAW_MS = 40  # 25 Hz
OUTLIER_COLOUR = "#c62828"
#: Residual classes of the ranging graph: (limit in sigmas, colour, label).
RESIDUAL_CLASSES = ((2.0, "#2e7d32", "residual within 2 sigma"),
                    (3.0, "#f9a825", "residual 2 to 3 sigma"),
                    (math.inf, OUTLIER_COLOUR, "outlier: beyond 3 sigma"))
#: The largest ellipse is drawn about this share of the plot's extent across.
ELLIPSE_SHARE = 0.1
ANCHOR_COLOUR = "#1565c0"
STOP_COLOUR = "#6a1b9a"
#: Ellipses: near black (with a white halo on the heatmap), never the outliers' red.
ELLIPSE_COLOUR = "#212121"
pg.setConfigOptions(antialias=True, background="w", foreground="#202020")


def ellipse_points(center, semi_axes, angle, n: int = 48, scale: float = 1.0) -> np.ndarray:
    """(n + 1, 2) points of an ellipse [m] (closed), semi-axes scaled by ``scale``."""
    t = np.linspace(0, 2 * np.pi, n + 1)
    a, b = semi_axes[0] * scale, semi_axes[1] * scale
    c, s = math.cos(angle), math.sin(angle)
    x = a * np.cos(t) * c - b * np.sin(t) * s
    y = a * np.cos(t) * s + b * np.sin(t) * c
    return np.column_stack([center[0] + x, center[1] + y])


def enlargement(largest_semi_axis_m: float, extent_m: float) -> float:
    """A 1-2-5 factor >= 1 that draws the largest ellipse about ELLIPSE_SHARE of a plot
    ``extent_m`` wide across."""
    if not largest_semi_axis_m > 0 or not extent_m > 0:
        return 1.0
    raw = ELLIPSE_SHARE * extent_m / (2 * largest_semi_axis_m)
    if raw <= 1.5:
        return 1.0
    mag = 10 ** math.floor(math.log10(raw))
    return float(next(f * mag for f in (5, 2, 1) if f * mag <= raw))


def stop_names(stop_ids, n: int) -> list[str]:
    """Short labels of tag stops: "3" for "T1@3" when one tag made every stop, else the id;
    numbered 1..n when the ids are not known."""
    ids = [str(s) for s in stop_ids] if stop_ids is not None else []
    if len(ids) != n:
        return [str(k + 1) for k in range(n)]
    tags = {s.split("@")[0] for s in ids if "@" in s}
    if len(tags) == 1 and all("@" in s for s in ids):
        return [s.split("@", 1)[1] for s in ids]
    return ids


def extent(xy) -> float:
    """The larger side [m] of the box around some points (0 for fewer than two)."""
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    return float(np.ptp(xy, axis=0).max()) if len(xy) > 1 else 0.0


def ellipse_polyline(centres_xy, axes, angles, scale: float) -> np.ndarray:
    """All ellipses as one NaN-separated (m, 2) polyline."""
    pts = []
    for c, ax, ang in zip(centres_xy, axes, angles):
        pts.append(ellipse_points(c, ax, ang, scale=scale))
        pts.append(np.full((1, 2), np.nan))
    return np.vstack(pts) if pts else np.zeros((0, 2))


def follow_data(vb: pg.ViewBox, items, padding: float, tolerance: float = 0.02) -> bool:
    """Set the view's range to the items' bounds (``autoRange``), unless they moved by less
    than ``tolerance`` of their size on every side since the range was last set for them: a
    new range re-draws both axes and moves every label, for a picture that looks the same.
    True when the range was set."""
    rect = vb.childrenBoundingRect(items=items)
    if rect is None or not rect.isValid():
        return False
    last = getattr(vb, "followed_rect", None)
    if last is not None:
        w, h = max(rect.width(), 1e-9), max(rect.height(), 1e-9)
        moved = (abs(rect.left() - last.left()) / w, abs(rect.right() - last.right()) / w,
                 abs(rect.top() - last.top()) / h, abs(rect.bottom() - last.bottom()) / h)
        if max(moved) < tolerance:
            return False
    vb.autoRange(padding=padding, items=items)
    vb.followed_rect = rect
    return True


class TurnPlotWidget(PaintsInTurns, pg.PlotWidget):
    """A PlotWidget that repaints in its turn (app.gui.turns)."""

    def __init__(self, parent=None, **kw) -> None:
        super().__init__(parent, **kw)
        self._init_turns()


class _View(TurnPlotWidget):
    """A PlotWidget with metre axes, an aspect lock, labels, a legend below and the timer."""

    def __init__(self, title: str, xlabel: str, ylabel: str, parent=None) -> None:
        super().__init__(parent)
        self.setTitle(title, size="10pt")
        self.setLabel("bottom", xlabel)
        self.setLabel("left", ylabel)
        for side in ("bottom", "left"):
            self.getAxis(side).enableAutoSIPrefix(False)
        self.setAspectLocked(True)
        self.showGrid(x=True, y=True, alpha=0.15)
        self.setMenuEnabled(False)
        self.legend = legend_below(self.getPlotItem())
        self.anchor_labels = Labels(self.getPlotItem(), ANCHOR_COLOUR)
        self.stop_labels = Labels(self.getPlotItem(), STOP_COLOUR, point_size=8, bold=False)
        self.scale_bar = EllipseScaleBar(self.getPlotItem())
        self._dirty = False
        self._relabel = False
        vb = self.getViewBox()
        vb.sigResized.connect(self._needs_labels)
        vb.sigRangeChanged.connect(self._needs_labels)
        self.timer = QTimer(self)
        self.timer.setInterval(REDRAW_MS)
        self.timer.timeout.connect(self._tick)
        self.timer.start()
        self.redraws = 0

    def _needs_labels(self, *args) -> None:
        self._relabel = True

    def _tick(self) -> None:
        if not (self._dirty or self._relabel) or not TURNS.take(self):
            return  # nothing to do, or another view is at work in this pass
        if self._dirty:
            self._dirty = False
            self.redraws += 1
            self.redraw()
            # the data alone sets the range (not the labels of the previous placement)
            follow_data(self.getViewBox(), self.data_items(), padding=0.1)
            self._relabel = True
            return  # the labels on the next tick: one event-loop pass does not do both
        if self._relabel:
            self._relabel = False
            fit_legend(self.legend, self.getViewBox().width())
            self.scale_bar.update_bar()
            self.place()

    def place(self) -> None:
        """Put the labels where they cover nothing (after a redraw, a resize or a zoom)."""
        place_labels(self.getPlotItem(), [self.anchor_labels, self.stop_labels])

    def redraw(self) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    def data_items(self) -> list:
        """The items whose extent the view's range follows."""
        return [self._anchors, self._stops, self._ellipses]

    def stop(self) -> None:
        self.timer.stop()

    def settled(self) -> bool:
        """Nothing left to draw or to label (a redraw, resize or zoom is pending otherwise)."""
        return not self._dirty and not self._relabel

    def text_items(self) -> list[pg.TextItem]:
        """The labels on the plot now (for the readability checks)."""
        return self.anchor_labels.items + self.stop_labels.items


class FloorPlanView(_View):
    """Anchors, tag stops, the ranging graph coloured by residual and 3-sigma ellipses (x-y)."""

    def __init__(self, title: str = "Floor plan (x-y)", parent=None) -> None:
        super().__init__(title, "x [m]", "y [m]", parent)
        self.base_title = title
        self._edges = []
        for _, colour, label in RESIDUAL_CLASSES:
            item = pg.PlotDataItem(pen=pg.mkPen(colour, width=1.6), connect="pairs", name=label)
            self.addItem(item)
            self._edges.append(item)
        self._plain = pg.PlotDataItem(pen=pg.mkPen("#9e9e9e", width=1), connect="pairs")
        self.addItem(self._plain)
        # outliers on top of the other links, the points on top of everything
        self._edges[-1].setPen(pg.mkPen(OUTLIER_COLOUR, width=2.4))
        self._edges[-1].setZValue(1)
        self._ellipses = pg.PlotDataItem(pen=pg.mkPen(ELLIPSE_COLOUR, width=1.5), connect="finite",
                                         name="anchor 3-sigma ellipse")
        self.addItem(self._ellipses)
        self._stops = pg.ScatterPlotItem(size=9, pen=pg.mkPen("w"), brush=pg.mkBrush(STOP_COLOUR),
                                         symbol="o", name="tag stop (number)")
        self.addItem(self._stops)
        self._anchors = pg.ScatterPlotItem(size=11, pen=pg.mkPen("w", width=1.2),
                                           brush=pg.mkBrush(ANCHOR_COLOUR), symbol="t1", name="anchor")
        self.addItem(self._anchors)
        for z, item in enumerate((self._ellipses, self._stops, self._anchors), start=2):
            item.setZValue(z)
        self.anchor_ids: tuple[str, ...] = ()
        self.stop_ids: tuple[str, ...] | None = None
        self.anchors_m = np.zeros((0, 3))
        self.stops_m = np.zeros((0, 3))
        self.edges: list[tuple[np.ndarray, np.ndarray, float]] = []
        self.ell: tuple = ()
        self.ellipse_scale = 1.0
        #: The floor plan's ImageItem when one is shown (set_floor_plan).
        self.floor_plan = None

    def set_floor_plan(self, plan) -> None:
        """A placed floor plan (app.core.site.floorplan, in this view's frame) under the graph, or
        None to take it away."""
        from app.gui.floorplan_view import plan_item

        if self.floor_plan is not None:
            self.removeItem(self.floor_plan)
            self.floor_plan = None
        if plan is not None:
            self.floor_plan = plan_item(plan)
            self.addItem(self.floor_plan)

    def set_positions(self, anchor_ids, anchors_m, stops_m, stop_ids=None) -> None:
        """Anchors (ids, (k, 3) [m]) and tag stops ((n, 3) [m], their ids if known)."""
        self.anchor_ids = tuple(anchor_ids)
        self.anchors_m = np.asarray(anchors_m, dtype=float).reshape(-1, 3)
        self.stops_m = np.asarray(stops_m, dtype=float).reshape(-1, 3)
        self.stop_ids = tuple(stop_ids) if stop_ids is not None else None
        self._dirty = True

    def set_edges(self, edges) -> None:
        """[(p (3,), q (3,), normalised residual or NaN)] of the ranging graph."""
        self.edges = list(edges)
        self._dirty = True

    def set_ellipses(self, centers, axes, angles, scale: float | None = None) -> None:
        """3-sigma ellipses (xy semi-axes (k, 2) [m], angles (k,) [rad]); enlarged by a 1-2-5
        factor to be seen on the plan (see ``enlargement``) unless ``scale`` is given."""
        axes = np.asarray(axes, dtype=float).reshape(-1, 2)
        centers = np.asarray(centers, dtype=float).reshape(-1, 3)
        big = float(axes.max()) if axes.size else 0.0
        if scale is None:
            scale = enlargement(big, extent(centers[:, :2]))
        self.ell = (centers, axes, np.asarray(angles, dtype=float))
        self.ellipse_scale = scale
        self._dirty = True

    def redraw(self) -> None:
        a = self.anchors_m
        self._anchors.setData(a[:, 0], a[:, 1])
        self._stops.setData(self.stops_m[:, 0], self.stops_m[:, 1])
        self.anchor_labels.set(self.anchor_ids, a[:, :2])
        self.stop_labels.set(stop_names(self.stop_ids, len(self.stops_m)), self.stops_m[:, :2])
        buckets = [[] for _ in RESIDUAL_CLASSES]
        plain = []
        for p, q, z in self.edges:
            if not np.isfinite(z):
                plain += [p[:2], q[:2]]
                continue
            k = next(i for i, (lim, _, _) in enumerate(RESIDUAL_CLASSES) if abs(z) < lim)
            buckets[k] += [p[:2], q[:2]]
        for item, pts in zip(self._edges, buckets):
            arr = np.array(pts).reshape(-1, 2)
            item.setData(arr[:, 0], arr[:, 1])
        arr = np.array(plain).reshape(-1, 2)
        self._plain.setData(arr[:, 0], arr[:, 1])
        arr = np.zeros((0, 2))
        big = 0.0
        if self.ell:
            c, ax, ang = self.ell
            arr = ellipse_polyline(c[:, :2], ax, ang, self.ellipse_scale)
            big = float(ax.max()) if ax.size else 0.0
        self._ellipses.setData(arr[:, 0], arr[:, 1])
        name = ("anchor 3-sigma ellipse" if self.ellipse_scale <= 1
                else f"anchor 3-sigma ellipse, {self.ellipse_scale:g}x enlarged")
        set_legend_text(self.legend, self._ellipses, name)
        self.scale_bar.set_scale(self.ellipse_scale, big)


class ElevationView(_View):
    """Side view (x-z): anchors, tag stops and the anchors' 3-sigma ellipses in x-z."""

    def __init__(self, title: str = "Elevation (x-z)", parent=None) -> None:
        super().__init__(title, "x [m]", "z [m]", parent)
        self._ellipses = pg.PlotDataItem(pen=pg.mkPen(ELLIPSE_COLOUR, width=1.5), connect="finite",
                                         name="anchor 3-sigma ellipse")
        self.addItem(self._ellipses)
        self._stops = pg.ScatterPlotItem(size=8, pen=pg.mkPen("w"), brush=pg.mkBrush(STOP_COLOUR),
                                         name="tag stop")
        self.addItem(self._stops)
        self._anchors = pg.ScatterPlotItem(size=12, pen=pg.mkPen("w", width=1.5),
                                           brush=pg.mkBrush(ANCHOR_COLOUR), symbol="t1", name="anchor")
        self.addItem(self._anchors)
        self.setAspectLocked(False)
        self.data = None
        self.ellipse_scale = 1.0

    def set_data(self, anchor_ids, anchors_m, stops_m, xz_axes, xz_angles, stop_ids=None) -> None:
        self.data = (tuple(anchor_ids), np.asarray(anchors_m, dtype=float).reshape(-1, 3),
                     np.asarray(stops_m, dtype=float).reshape(-1, 3),
                     np.asarray(xz_axes, dtype=float).reshape(-1, 2), np.asarray(xz_angles, dtype=float),
                     tuple(stop_ids) if stop_ids is not None else None)
        self._dirty = True

    def place(self) -> None:
        # stop labels would crowd a side view where stops share heights: anchors only
        place_labels(self.getPlotItem(), [self.anchor_labels],
                     markers_xy=[self.data[2][:, [0, 2]]] if self.data else ())

    def redraw(self) -> None:
        ids, a, st, axes, ang, _ = self.data
        self._anchors.setData(a[:, 0], a[:, 2])
        self._stops.setData(st[:, 0], st[:, 2])
        self.anchor_labels.set(ids, a[:, [0, 2]])
        big = float(axes.max()) if axes.size else 0.0
        # the axes are not to the same scale here: the shorter side bounds the enlargement
        pts = np.vstack([a[:, [0, 2]], st[:, [0, 2]]])
        self.ellipse_scale = scale = enlargement(big, min(np.ptp(pts, axis=0)) if len(pts) > 1 else 0.0)
        arr = ellipse_polyline(a[:, [0, 2]], axes, ang, scale)
        self._ellipses.setData(arr[:, 0], arr[:, 1])
        name = "anchor 3-sigma ellipse" if scale <= 1 else f"anchor 3-sigma ellipse, {scale:g}x"
        set_legend_text(self.legend, self._ellipses, name)
        self.scale_bar.set_scale(scale, big)
