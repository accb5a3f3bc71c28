"""Range counts kept up to date as exchanges arrive: O(new rows) per refresh, not O(all).

The pages and the topology step read, several times a second, how many ranges each pair of
devices and each tag stop has. :class:`LinkCounter` adds only the rows that came in since
the last call to its count matrices (a collector only ever appends, and a row's tag stop is
fixed when it arrives), and answers the same as :func:`app.workflow.ranges.stop_statuses`
and :func:`app.workflow.ranges.anchor_links` over the whole snapshot.
"""

from __future__ import annotations

from typing import Iterable

import numpy as np

from app.core.site.flow import MIN_RANGES_PER_LINK, StopStatus


class LinkCounter:
    """Ranges per device pair and per (tag stop, device), updated from growing snapshots."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.n = 0
        self.ids: tuple[str, ...] = ()
        self.stops: tuple[str, ...] = ()
        self.pairs = np.zeros((0, 0), dtype=np.int64)
        self.at_stop = np.zeros((0, 0), dtype=np.int64)  # (stop, device)

    def _grow(self, n_ids: int, n_stops: int) -> None:
        if n_ids > self.pairs.shape[0]:
            p = np.zeros((n_ids, n_ids), dtype=np.int64)
            k = self.pairs.shape[0]
            p[:k, :k] = self.pairs
            self.pairs = p
        if n_stops > self.at_stop.shape[0] or n_ids > self.at_stop.shape[1]:
            s = np.zeros((max(n_stops, self.at_stop.shape[0]), max(n_ids, self.at_stop.shape[1])),
                         dtype=np.int64)
            s[:self.at_stop.shape[0], :self.at_stop.shape[1]] = self.at_stop
            self.at_stop = s

    def update(self, ex) -> int:
        """Count the rows of ``ex`` not seen yet; returns how many were new.

        A snapshot that is not a continuation of the last one (fewer rows, other ids: a new
        phase) starts the counts again.
        """
        if len(ex) < self.n or ex.ids[:len(self.ids)] != self.ids or \
                ex.stops[:len(self.stops)] != self.stops:
            self.reset()
        new = len(ex) - self.n
        self.ids, self.stops = tuple(ex.ids), tuple(ex.stops)
        self._grow(len(self.ids), len(self.stops))
        if new <= 0:
            return 0
        a, b, stop = ex.a[self.n:], ex.b[self.n:], ex.stop[self.n:]
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        np.add.at(self.pairs, (lo, hi), 1)
        sel = stop >= 0
        if sel.any():
            np.add.at(self.at_stop, (stop[sel], a[sel]), 1)
            np.add.at(self.at_stop, (stop[sel], b[sel]), 1)
        self.n = len(ex)
        return new

    def between(self, x: str, y: str) -> int:
        if x not in self.ids or y not in self.ids:
            return 0
        i, j = sorted((self.ids.index(x), self.ids.index(y)))
        return int(self.pairs[i, j])

    def stop_statuses(self, anchors: Iterable[str]) -> dict[str, StopStatus]:
        """As :func:`app.workflow.ranges.stop_statuses` over everything counted."""
        anchors = [a for a in anchors if a in self.ids]
        col = {a: self.ids.index(a) for a in anchors}
        out = {}
        for k, s in enumerate(self.stops):
            per = tuple((a, int(self.at_stop[k, col[a]])) for a in anchors
                        if self.at_stop[k, col[a]])
            out[s] = StopStatus(s, k, per)
        return out

    def anchor_links(self, anchors: Iterable[str],
                     min_ranges: int = MIN_RANGES_PER_LINK) -> dict[str, tuple[str, ...]]:
        """As :func:`app.workflow.ranges.anchor_links` over everything counted."""
        anchors = list(anchors)
        return {a: tuple(b for b in anchors if b != a and self.between(a, b) >= min_ranges)
                for a in anchors}
