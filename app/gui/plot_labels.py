"""Readable annotations for the pyqtgraph views: labels that never sit on each other, a
legend outside the data, and a scale bar for enlarged ellipses.

Labels are placed in pixels (scene coordinates) after the view's range is known: each label
tries eight positions around its point at growing distances and takes the first one that
overlaps no label placed before, no marker and stays inside the plot; points closer than a
few pixels share one label ("A1, A4"). A label placed far from its point gets a thin line to it. When every place within GAPS_PX covers a label,
places further out are tried; when none is free either, the group is placed again with points
farther apart sharing labels ("8, 10"), so that labels do not sit on each other. The views call :func:`place_labels` on every redraw
and whenever the view is resized or its range changes.
"""

from __future__ import annotations

import math

import numpy as np
import pyqtgraph as pg

from app.gui import pgfix  # noqa: F401  (pyqtgraph issue 472)
from PySide6.QtCore import QPointF, QRectF, Qt
from PySide6.QtGui import QFont

#: Markers are kept clear of labels by this many pixels around their centre.
MARKER_PX = 7.0
#: Points closer than this [px] share one label.
MERGE_PX = 9.0
#: Distances [px] of a label's corner from its point, tried in turn.
GAPS_PX = (3.0, 12.0, 24.0, 40.0)
#: Further distances [px], tried only when every place at GAPS_PX covers another label.
FAR_GAPS_PX = (56.0, 76.0, 100.0)
#: A label farther than this [px] from its point gets a thin line to it.
LEADER_PX = 18.0
#: Placements tried with a growing merge distance before labels may cover each other.
MERGE_ROUNDS = 6


def label_font(point_size: int = 9, bold: bool = True) -> QFont:
    font = QFont()
    font.setPointSize(point_size)
    font.setBold(bold)
    return font


def _candidates(p: QPointF, w: float, h: float, gaps=GAPS_PX):
    """(distance [px], rectangle) of a w x h label around point p, nearest first."""
    for d in gaps:
        for dx, dy in ((d, -d - h), (-d - w, -d - h), (d, d), (-d - w, d),
                       (d + 2, -h / 2), (-d - 2 - w, -h / 2), (-w / 2, -d - 2 - h), (-w / 2, d + 2)):
            yield d, QRectF(p.x() + dx, p.y() + dy, w, h)


def _overlap(r: QRectF, others) -> float:
    area = 0.0
    for o in others:
        i = r.intersected(o)
        if not i.isEmpty():
            area += i.width() * i.height()
    return area


def merge_close(names, xy_px: np.ndarray, merge_px: float = MERGE_PX) -> list[tuple[str, int]]:
    """[(label text, index of the point it is drawn at)]: points within ``merge_px`` share one."""
    out: list[tuple[list[str], int]] = []
    for k, name in enumerate(names):
        for group in out:
            if np.hypot(*(xy_px[k] - xy_px[group[1]])) < merge_px:
                group[0].append(name)
                break
        else:
            out.append(([name], k))
    return [(", ".join(g), k) for g, k in out]


class Labels:
    """A set of TextItems for named points of one plot, placed without overlaps."""

    def __init__(self, plot: pg.PlotItem, colour: str, fill=None, point_size: int = 9,
                 bold: bool = True) -> None:
        self.plot = plot
        self.colour = colour
        self.fill = fill if fill is not None else pg.mkBrush(255, 255, 255, 215)
        self.font = label_font(point_size, bold)
        self.items: list[pg.TextItem] = []
        self.names: list[str] = []
        self.xy = np.zeros((0, 2))
        self.leader: pg.PlotCurveItem | None = None

    def set(self, names, xy) -> None:
        self.names = [str(n) for n in names]
        self.xy = np.asarray(xy, dtype=float).reshape(-1, 2)

    def clear(self) -> None:
        for t in self.items:
            self.plot.removeItem(t)
        self.items = []
        if self.leader is not None:
            self.plot.removeItem(self.leader)
            self.leader = None

    def item(self, k: int, text: str) -> pg.TextItem:
        """The ``k``-th label showing ``text``: the one already on the plot when there is one
        (making TextItems and adding them to the scene is what costs, not moving them)."""
        if k < len(self.items):
            t = self.items[k]
            if t.textItem.toPlainText() != text:
                t.setText(text, color=self.colour)
            return t
        t = pg.TextItem(text, color=self.colour, anchor=(0, 0), fill=self.fill)
        t.setFont(self.font)
        t.setZValue(30)
        self.plot.addItem(t)
        self.items.append(t)
        return t

    def set_leaders(self, points) -> None:
        """Thin lines from points to their labels placed far away ([start, end, ...] in the
        plot's coordinates); one item for all of them."""
        if not points and self.leader is None:
            return
        if self.leader is None:
            self.leader = pg.PlotCurveItem(pen=pg.mkPen(self.colour, width=1), connect="pairs")
            self.leader.setZValue(29)
            self.plot.addItem(self.leader)
        xs = np.array([q.x() for q in points], dtype=float)
        ys = np.array([q.y() for q in points], dtype=float)
        self.leader.setData(xs, ys, connect="pairs")

    def keep(self, n: int) -> None:
        """Remove the labels after the first ``n``."""
        for t in self.items[n:]:
            self.plot.removeItem(t)
        del self.items[n:]


def place_labels(plot: pg.PlotItem, groups: list[Labels], markers_xy=(), avoid=()) -> None:
    """Redraw every group's labels at free places (see module docstring).

    ``markers_xy``: further data points [(n, 2) arrays] that labels must not cover;
    ``avoid``: scene rectangles (a scale bar) they must not cover either.
    """
    vb = plot.getViewBox()
    bounds = vb.sceneBoundingRect()
    marks = []
    for g in groups:
        for x, y in g.xy:
            marks.append(vb.mapViewToScene(QPointF(float(x), float(y))))
    for arr in markers_xy:
        for x, y in np.asarray(arr, dtype=float).reshape(-1, 2):
            if math.isfinite(x) and math.isfinite(y):
                marks.append(vb.mapViewToScene(QPointF(float(x), float(y))))
    blocked = [QRectF(m.x() - MARKER_PX, m.y() - MARKER_PX, 2 * MARKER_PX, 2 * MARKER_PX)
               for m in marks]
    placed: list[QRectF] = [QRectF(r) for r in avoid]
    for g in groups:
        if not g.names:
            g.keep(0)
            continue
        px = np.array([[q.x(), q.y()] for q in
                       (vb.mapViewToScene(QPointF(float(x), float(y))) for x, y in g.xy)])
        merge_px = MERGE_PX
        for attempt in range(MERGE_ROUNDS):
            rects = _place_group(g, px, merge_px, placed, blocked, bounds)
            if rects is not None or attempt == MERGE_ROUNDS - 1:
                break
            merge_px *= 1.6  # crowded: nearby points share labels, then try again
        if rects is None:  # the last round, placed whatever it costs
            rects = _place_group(g, px, merge_px, placed, blocked, bounds, force=True)
        segments = []
        for t, (r, p) in zip(g.items, rects):
            t.setPos(vb.mapSceneToView(r.topLeft()))
            if _distance(r, p) > LEADER_PX:  # far from its point: a line says whose it is
                q = _nearest_on(r, p)
                d = math.hypot(q.x() - p.x(), q.y() - p.y())
                start = QPointF(p.x() + (q.x() - p.x()) * MARKER_PX / d,
                                p.y() + (q.y() - p.y()) * MARKER_PX / d)
                segments += [vb.mapSceneToView(start), vb.mapSceneToView(q)]
        g.set_leaders(segments)
        placed.extend(r for r, _ in rects)
        g.keep(len(rects))


def _nearest_on(r: QRectF, p: QPointF) -> QPointF:
    """The point of rectangle ``r`` nearest to ``p``."""
    return QPointF(min(max(p.x(), r.left()), r.right()), min(max(p.y(), r.top()), r.bottom()))


def _distance(r: QRectF, p: QPointF) -> float:
    q = _nearest_on(r, p)
    return math.hypot(q.x() - p.x(), q.y() - p.y())


def _place_group(g: Labels, px: np.ndarray, merge_px: float, placed, blocked, bounds: QRectF,
                 force: bool = False) -> list[tuple[QRectF, QPointF]] | None:
    """(rectangle, its point) of each of the group's labels (points within ``merge_px``
    sharing one); None when one of them finds no place clear of the other labels (unless
    ``force``)."""
    rects: list[tuple[QRectF, QPointF]] = []
    for n, (text, k) in enumerate(merge_close(g.names, px, merge_px)):
        t = g.item(n, text)
        size = t.textItem.boundingRect()
        w, h = size.width(), size.height()
        p = QPointF(px[k, 0], px[k, 1])
        own = QRectF(p.x() - MARKER_PX, p.y() - MARKER_PX, 2 * MARKER_PX, 2 * MARKER_PX)
        others = [b for b in blocked if b != own]
        taken = placed + [r for r, _ in rects]
        best = _best_place(p, w, h, taken, others, bounds, GAPS_PX)
        if _overlap(best, taken) > 0:  # look further out
            best = _best_place(p, w, h, taken, others, bounds, GAPS_PX + FAR_GAPS_PX)
            if _overlap(best, taken) > 0 and not force:
                return None
        rects.append((best, p))
    return rects


def _best_place(p: QPointF, w: float, h: float, placed, others, bounds: QRectF, gaps) -> QRectF:
    """The cheapest of the candidate rectangles around ``p`` (overlaps, leaving the plot and
    distance from the point all cost)."""
    best, best_cost = None, math.inf
    for gap, r in _candidates(p, w, h, gaps):
        outside = 0.0 if bounds.contains(r) else 4 * w * h
        # a label far from its point is read as another point's: distance costs too
        cost = (4 * _overlap(r, placed) + 0.5 * _overlap(r, others) + outside
                + 8.0 * (gap - gaps[0]))
        if cost < best_cost:
            best, best_cost = r, cost
        if cost == 0:
            break
    return best


def legend_below(plot: pg.PlotItem, size: str = "8pt") -> pg.LegendItem:
    """A legend in its own row under the x axis (never on the data); items added to the plot
    with a ``name`` are entered automatically. One column until :func:`fit_legend` knows
    how wide the plot is."""
    legend = pg.LegendItem(offset=None, colCount=1, labelTextSize=size, frame=False,
                           horSpacing=6, verSpacing=-4)
    # the legend must not widen the plot beyond its view: fit_legend sets the columns
    legend.setMinimumWidth(10)
    plot.layout.addItem(legend, 4, 1)
    plot.legend = legend
    return legend


def fit_legend(legend: pg.LegendItem, width_px: float) -> int:
    """Lay the legend's entries out in as many columns as fit in ``width_px`` (the width of
    the plot's view box, which the legend sits under); the count."""
    items = legend.items
    if not items:
        return 0
    gap = 2 * legend.layout.horizontalSpacing() + 8
    widths = [s.boundingRect().width() + lab.item.boundingRect().width() + gap for s, lab in items]
    n = len(items)
    while n > 1:
        cols = [max(widths[k::n]) for k in range(n)]
        if sum(cols) <= width_px - 4:
            break
        n -= 1
    if n != getattr(legend, "fitted_columns", None):
        lay = legend.layout
        for i in range(lay.count() - 1, -1, -1):
            lay.removeAt(i)
        for k, (sample, label) in enumerate(items):
            lay.addItem(sample, k // n, 2 * (k % n), alignment=Qt.AlignmentFlag.AlignVCenter)
            lay.addItem(label, k // n, 2 * (k % n) + 1)
        legend.columnCount = n
        legend.rowCount = -(-len(items) // n)
        legend.fitted_columns = n
        legend.updateSize()
    return n


def nice_length(target: float) -> float:
    """The 1-2-5 number nearest below ``target`` (> 0)."""
    mag = 10 ** math.floor(math.log10(target))
    return next(f * mag for f in (5, 2, 1) if f * mag <= target * 1.0000001)


def format_m(value_m: float) -> str:
    """A length in metres with the digits it needs (0.02 m, 0.005 m, 1.5 m)."""
    return f"{value_m:.3g} m"


class EllipseScaleBar(pg.GraphicsWidget):
    """A row under the plot's legend: a bar as long on screen as ``length_m`` of an ellipse
    drawn ``factor`` x enlarged, and the words for it. Hidden when the ellipses are to scale.
    """

    HEIGHT_PX = 18

    def __init__(self, plot: pg.PlotItem) -> None:
        super().__init__()
        self.vb = plot.getViewBox()
        self.length_m = 0.0
        self.factor = 1.0
        self.font = label_font(8, False)
        self.text = ""
        self.bar_px = 0.0
        self.shown: bool | None = None
        self.setMinimumWidth(10)
        self.setMaximumHeight(self.HEIGHT_PX)
        self.setMinimumHeight(self.HEIGHT_PX)
        plot.layout.addItem(self, 5, 1)
        self.vb.sigRangeChanged.connect(self.update_bar)
        self.vb.sigResized.connect(self.update_bar)
        self.setVisible(False)

    def set_scale(self, factor: float, largest_axis_m: float) -> None:
        """Show the bar for ellipses ``factor`` x enlarged whose largest semi-axis is given."""
        self.factor = float(factor)
        # about as long as the largest ellipse is across
        self.length_m = nice_length(2 * largest_axis_m) if largest_axis_m > 0 else 0.0
        shown = self.factor > 1 and self.length_m > 0
        if shown != self.shown:  # a change of height re-lays the plot out
            self.shown = shown
            self.setVisible(shown)
            self.setMaximumHeight(self.HEIGHT_PX if shown else 0)
            self.setMinimumHeight(self.HEIGHT_PX if shown else 0)
        self.update_bar()

    def update_bar(self, *args) -> None:
        if not self.isVisible():
            return
        px = self.vb.viewPixelSize()[0]
        if not px > 0:
            return
        self.bar_px = self.length_m * self.factor / px
        self.text = (f"= {format_m(self.length_m)} on the ellipses (drawn {self.factor:g}x "
                     "enlarged)")
        self.update()

    def text_width_px(self) -> float:
        """How wide the bar and its words are [px] (for the readability checks)."""
        from PySide6.QtGui import QFontMetricsF

        return 12 + self.bar_px + 6 + QFontMetricsF(self.font).horizontalAdvance(self.text)

    def paint(self, p, *args) -> None:
        if not self.text:
            return
        h = self.size().height()
        p.setPen(pg.mkPen("#212121"))
        p.setBrush(pg.mkBrush("#212121"))
        p.drawRect(QRectF(12, h / 2 - 2, self.bar_px, 4))
        p.setFont(self.font)
        p.drawText(QRectF(12 + self.bar_px + 6, 0, max(self.size().width() - self.bar_px - 18, 1), h),
                   int(Qt.AlignmentFlag.AlignLeft | Qt.AlignmentFlag.AlignVCenter), self.text)


def set_legend_text(legend: pg.LegendItem, item, text: str) -> None:
    """Rename ``item``'s legend entry; nothing happens when the text is the same (pyqtgraph
    re-lays the whole plot out for every setText, and the views re-label it all after)."""
    label = legend.getLabel(item)
    if label is not None and label.text != text:
        label.setText(text)
