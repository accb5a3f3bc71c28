"""One view's heavy step per event-loop pass: the views of a page take turns.

Every view redraws on its own 25 Hz timer, and timers started together fire in the same
event-loop pass: the heatmap and the elevation of the uncertainty page both redrew, then
both repainted, in one pass after each solve. :data:`TURNS` lets one view (or page) do a
heavy step (a redraw, a label placement, texts that re-lay the page out) and makes every
other one wait until Qt has run the pass that follows it (the repaint) and ``GAP_S`` more,
longer than the watchdog's 10 ms beat: each step and its repaint are one short pass of
their own. A view that had to wait goes first at its next chance, unless it has not asked
again for ``STALE_S`` (a view on a page that is gone does not hold the others back).
"""

from __future__ import annotations

import time

from PySide6.QtCore import QTimer

#: After a heavy step's pass, the others wait this long [s]: well over the 10 ms watch beat
#: even when a loaded machine runs the GUI thread late.
GAP_S = 0.025
#: A waiting view that has not asked again for this long [s] loses its place; a step whose
#: pass never ended (no event loop) is taken as over after it too.
STALE_S = 0.5


class Turns:
    """Who may do a heavy step now (see module docstring); GUI thread only."""

    def __init__(self, gap_s: float = GAP_S, clock=time.perf_counter) -> None:
        self.gap_s = gap_s
        self.clock = clock
        self.free_at = -float("inf")
        self.busy_since: float | None = None
        #: id(view) -> (when it first had to wait, when it last asked) [s], oldest first.
        self.waiting: dict[int, tuple[float, float]] = {}
        self.granted = 0
        self.deferred = 0

    def take(self, view) -> bool:
        """True when ``view`` may do its heavy step now; False: ask again at the next tick."""
        now = self.clock()
        me = id(view)
        for key in [k for k, (_, last) in self.waiting.items() if now - last > STALE_S]:
            del self.waiting[key]
        if self.busy_since is not None and now - self.busy_since > STALE_S:
            self.busy_since = None
        first = next(iter(self.waiting), me)
        if self.busy_since is not None or now < self.free_at or first != me:
            since, _ = self.waiting.get(me, (now, now))
            self.waiting[me] = (since, now)
            self.deferred += 1
            return False
        self.waiting.pop(me, None)
        self.busy_since = now
        self.granted += 1
        QTimer.singleShot(0, self._release)  # runs once this pass (and its repaint) is over
        return True

    def _release(self) -> None:
        self.busy_since = None
        self.free_at = self.clock() + self.gap_s


#: The GUI thread's turns (every view of the wizard asks this one).
TURNS = Turns()


#: Set while a picture of the whole window is taken (:func:`painting_everything`).
_FORCED = [0]
#: A deferred repaint is tried again after this long [ms].
RETRY_MS = 20


class painting_everything:
    """``with painting_everything(): widget.grab()``: every view paints now (a screenshot
    must show the views as they are, not the picture of their last turn)."""

    def __enter__(self):
        _FORCED[0] += 1
        return self

    def __exit__(self, *exc) -> None:
        _FORCED[0] -= 1


class PaintsInTurns:
    """Mixin for a pyqtgraph GraphicsView: a repaint is a heavy step that takes a turn.

    A page switch or a re-layout asks every view of the page to repaint in one pass; with
    this mixin a view whose turn it is not keeps the picture it last painted (its viewport
    is opaque: Qt leaves the pixels there) and repaints at its turn, a few tens of ms later.
    Where there is no picture yet (just shown, or resized) it shows the background colour.
    """

    def _init_turns(self) -> None:
        from PySide6.QtCore import Qt

        self._painted_size = None
        self._retry_due = False
        self.viewport().setAttribute(Qt.WidgetAttribute.WA_OpaquePaintEvent, True)
        self.deferred_paints = 0

    def paintEvent(self, ev) -> None:  # noqa: N802 - Qt's name
        vp = self.viewport()
        size = vp.size()
        if _FORCED[0] or TURNS.take(self):
            super().paintEvent(ev)
            self._painted_size = size if vp.isVisible() else None
            return
        self.deferred_paints += 1
        if self._painted_size != size:  # no picture of this size: the background for now
            from PySide6.QtGui import QPainter

            painter = QPainter(vp)
            painter.fillRect(ev.rect(), self.backgroundBrush())
            painter.end()
        if not self._retry_due:
            self._retry_due = True
            QTimer.singleShot(RETRY_MS, self._retry_paint)

    def _retry_paint(self) -> None:
        self._retry_due = False
        self.viewport().update()

    def hideEvent(self, ev) -> None:  # noqa: N802 - Qt's name
        self._painted_size = None  # the pixels there belong to another page once shown again
        super().hideEvent(ev)
