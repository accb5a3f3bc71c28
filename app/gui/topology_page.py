"""Step 3: topology discovery (paper Section III-B): the tag carried to several stops.

The anchors range to each other all the time; the tag is carried to one stop after the
other and left there while the anchors range to it. After each stop the topology is solved
in the background (a new solve replaces a running one) and drawn: anchors and stops in the
relative frame, the ranging graph coloured by each link's residual (eq. 15). At the end the
clock offsets of every device are taken from the exchanges' own ratios (eq. 5) and stored.
"""

from __future__ import annotations

import time

import numpy as np
from PySide6.QtWidgets import (QAbstractItemView, QHBoxLayout, QHeaderView, QLabel, QPushButton,
                               QTableWidget, QTableWidgetItem, QVBoxLayout)

from app.core.flow import MIN_ANCHORS_PER_STOP, MIN_TAG_STOPS, PageId
from app.gui.views import FloorPlanView
from app.gui.widgets import FlowPage, ProgressRow
from app.workflow import devicecal as dc
from app.workflow import ranges as rg
from app.workflow import solver

#: Give up waiting for enough anchors at a stop after this long [s].
STOP_TIMEOUT_S = 30.0


def graph_edges(outcome) -> list:
    """[(p, q, normalised residual)] for the floor plan from a solve outcome."""
    res, data = outcome.result, outcome.data
    pos = {d: res.positions_m[k] for k, d in enumerate(res.ids)}
    sig = {}
    for i, j, s in zip(data.from_index, data.to_index, data.std_m):
        a, b = data.device_ids[i], data.device_ids[j]
        sig[(a, b) if a < b else (b, a)] = float(s)
    out = []
    for (a, b), r in outcome.residuals.items():
        if a in pos and b in pos:
            s = sig.get((a, b), np.nan)
            out.append((pos[a], pos[b], r / s if s > 0 else np.nan))
    return out


class TopologyPage(FlowPage):
    """Tag stops, their ranges per anchor, and the discovered topology."""

    page_id = PageId.TOPOLOGY
    ok_text = "Topology found: press Next to enter the surveyed anchors."

    def __init__(self, ctx, parent=None) -> None:
        super().__init__(ctx, parent)
        self.setSubTitle("Carry the tag to a stop, leave it there while the anchors range to it, "
                         "then go on to the next. Spread the stops over the whole area.")
        row = QHBoxLayout()
        self.plan = FloorPlanView("Discovered topology (relative frame, before alignment)")
        row.addWidget(self.plan, 3)
        side = QVBoxLayout()
        self.table = QTableWidget(0, 3)
        self.table.setHorizontalHeaderLabels(("tag stop", "anchors", "ranges"))
        self.table.horizontalHeaderItem(1).setToolTip("anchors with enough ranges to the tag there")
        self.table.setEditTriggers(QAbstractItemView.EditTrigger.NoEditTriggers)
        self.table.verticalHeader().setVisible(False)
        self.table.horizontalHeader().setSectionResizeMode(QHeaderView.ResizeMode.Stretch)
        side.addWidget(self.table, 1)
        self.links = QLabel("")
        self.links.setWordWrap(True)
        side.addWidget(self.links)
        self.solve_label = QLabel("")
        self.solve_label.setWordWrap(True)
        side.addWidget(self.solve_label)
        row.addLayout(side, 2)
        self.body.addLayout(row, 1)
        buttons = QHBoxLayout()
        self.instruction = QLabel("")
        self.instruction.setObjectName("instruction")
        self.instruction.setWordWrap(True)
        buttons.addWidget(self.instruction, 1)
        self.record_button = QPushButton("Carry the tag there and record" if ctx.simulated
                                         else "The tag is at the stop: record")
        self.record_button.clicked.connect(self._record_clicked)
        buttons.addWidget(self.record_button)
        self.auto_button = QPushButton("Record every stop (simulated technician)")
        self.auto_button.clicked.connect(self.run_all)
        self.auto_button.setVisible(ctx.simulated)
        buttons.addWidget(self.auto_button)
        self.body.addLayout(buttons)
        self.progress = ProgressRow()
        self.progress.cancelled.connect(self.cancel)
        self.body.addWidget(self.progress)
        self.k = 0
        self.current: tuple | None = None
        self.auto = False
        self.solve_run = 0
        self.solves = 0
        self.clocks_done = False
        self.started = False
        self.tag = None
        ctx.solver.finished.connect(self._solved)
        ctx.solver.failed.connect(self._solve_failed)
        ctx.solver.progressed.connect(self._solve_progress)
        ctx.hands.finished.connect(self._hands_done)

    @property
    def n_stops(self) -> int:
        return len(self.ctx.site.tag_path) if self.ctx.site is not None else 0

    def initializePage(self) -> None:
        if not self.started:  # once: the devices are mounted; a new phase of data
            self.started = True
            self.ctx.new_phase()
            self.ctx.set_ranging(None)
            self.tag = self.ctx.tags[0] if self.ctx.tags else None
            self._instruct()
        super().initializePage()

    def _instruct(self) -> None:
        if self.tag is None:
            self.instruction.setText("No tag is connected: connect a tag to carry to the stops.")
            self.record_button.setEnabled(False)
            return
        if self.n_stops and self.k >= self.n_stops:
            self.instruction.setText(f"All {self.n_stops} stops recorded. The anchors keep "
                                     "ranging to each other while the topology is solved.")
            return
        total = self.n_stops or "as many as you like (at least 4)"
        self.instruction.setText(f"<b>Stop {self.k + 1}</b> of {total}: carry tag <b>{self.tag}</b> "
                                 "there, put it down, step away, then press Record.")

    def run_all(self) -> None:
        self.auto = True
        self._next_auto()

    def _record_clicked(self) -> None:
        if self.ctx.sim is not None:
            self._next_auto()  # the simulated technician carries the tag to this stop
        else:
            self.record_stop()

    def _next_auto(self) -> None:
        if self.current is not None or self.ctx.sim is None or self.k >= self.n_stops:
            self.auto = self.auto and self.k < self.n_stops
            return
        self.busy = True
        self._pending_move = self.k
        self.ctx.hands.start(self.ctx.sim.tag_to_stop, self.tag, self.k)

    def _hands_done(self, run_id: int, value) -> None:
        if getattr(self, "_pending_move", None) == self.k and self.current is None:
            self._pending_move = None
            self.record_stop()

    def record_stop(self) -> None:
        if self.current is not None or self.tag is None:
            return
        name = rg.stop_id(self.tag, self.k)
        t = time.monotonic()
        self.ctx.collector.begin_stop(name, t)
        dwell = self.ctx.stop_seconds / (self.ctx.speed if self.ctx.simulated else 1.0)
        self.current = (name, t, dwell)
        self.busy = True
        self.record_button.setEnabled(False)
        self.progress.begin(f"recording at {name}")

    def cancel(self) -> None:
        self.auto = False
        if self.current is not None:
            self.ctx.collector.end_stop(time.monotonic())
        self.current = None
        self.busy = False
        self.record_button.setEnabled(True)
        self.progress.idle("cancelled")

    def refresh(self) -> None:
        ctx = self.ctx
        ex = ctx.collector.snapshot()
        stops = rg.stop_statuses(ex, ctx.anchors, ctx.tags)
        ctx.session.stops = stops
        if self.current is not None:
            name, t0, dwell = self.current
            st = stops.get(name)
            have = st.anchors_with() if st else 0
            need = min(len(ctx.anchors), MIN_ANCHORS_PER_STOP)
            elapsed = time.monotonic() - t0
            self.progress.set(min(1.0, elapsed / (dwell + ctx.collector.settle_s)),
                              f"{name}: {have} anchors with enough ranges")
            if (elapsed >= dwell + ctx.collector.settle_s and have >= need) or elapsed > STOP_TIMEOUT_S:
                self._stop_done(name)
        ctx.session.anchor_links = rg.anchor_links(ex, ctx.anchors)
        self._fill(stops)

    def _stop_done(self, name: str) -> None:
        self.ctx.collector.end_stop(time.monotonic())
        self.current = None
        self.k += 1
        self.record_button.setEnabled(True)
        self.progress.idle(f"{name} recorded")
        self._instruct()
        if len(self.ctx.session.stops) >= MIN_TAG_STOPS - 1:
            self._solve()
        if self.auto and self.k < self.n_stops:
            self._next_auto()
        else:
            self.auto = False
            self.busy = self.ctx.solver.busy
            if self.n_stops and self.k >= self.n_stops:
                self.record_button.setEnabled(False)

    def _solve(self) -> None:
        self.solve_run = self.ctx.solve(surveyed=False)
        self.busy = True
        self.solve_label.setText("solving the topology in the background ...")

    def _solve_progress(self, run_id: int, f: float, text: str) -> None:
        if run_id == self.solve_run and self.isVisible():
            self.solve_label.setText(f"solving: {text} ({100 * f:.0f} %)")

    def _solved(self, run_id: int, out) -> None:
        if run_id != self.solve_run or out.surveyed:
            return
        self.ctx.take_outcome(out)
        self.solves += 1
        res = out.result
        anchors = [k for k, r in enumerate(res.roles) if r == "anchor"]
        stops = [k for k, r in enumerate(res.roles) if r == "tag"]
        self.plan.set_positions([res.ids[k] for k in anchors], res.positions_m[anchors],
                                res.positions_m[stops], stop_ids=[res.ids[k] for k in stops])
        self.plan.set_edges(graph_edges(out))
        ids, centres, axes, angles = solver.xy_ellipses(res)
        self.plan.set_ellipses(centres, axes, angles)
        listed = [f"{o.from_id}-{o.to_id} ({o.residual_m:+.2f} m)" for o in res.outliers
                  if o.coord is None]
        outl = ", ".join(listed[:6]) + (f" and {len(listed) - 6} more" if len(listed) > 6 else "")
        self.solve_label.setText(
            f"Solve {self.solves}: {out.rows} ranges over {out.data.n_rows} links in "
            f"{out.seconds:.1f} s; one range scatters {out.sigma_one_m:.3f} m. "
            f"Outliers (NLOS or reflections): {outl or 'none'}.")
        self.busy = self.current is not None or self.auto
        if not self.auto and self.current is None and self.k >= max(self.n_stops, MIN_TAG_STOPS):
            self._clocks()

    def _solve_failed(self, run_id: int, message: str) -> None:
        if run_id == self.solve_run:
            from app.core.flow import ResultStatus

            self.ctx.session.topology = ResultStatus(False, message, False)
            self.solve_label.setText(f"The topology could not be solved yet: {message}")
            self.busy = self.current is not None or self.auto

    def _clocks(self) -> None:
        """Clock offsets against the first device, from every exchange of the mounted network."""
        if self.clocks_done:
            return
        ctx = self.ctx
        ref = ctx.ranging[0]
        try:
            clocks = dc.clock_offsets(ctx.collector.snapshot(), ref)
        except Exception as exc:  # noqa: BLE001 - too little data is shown, not fatal
            ctx.status_message.emit(f"clock offsets not measured: {exc}")
            return
        ctx.set_clock(clocks, ref, "relative")
        dc.save(ctx.store, ctx.session.devices, {}, clocks, clock_kind="relative",
                clock_reference=ref, site=ctx.session.site or None, session=ctx.session_id)
        self.clocks_done = True

    def _fill(self, stops) -> None:
        items = sorted(stops.values(), key=lambda s: s.index)
        if self.table.rowCount() != len(items):
            self.table.setRowCount(len(items))
        for r, st in enumerate(items):
            cells = (st.id, f"{st.anchors_with()} of {len(self.ctx.anchors)}",
                     str(sum(n for _, n in st.ranges_per_anchor)))
            for c, text in enumerate(cells):
                item = self.table.item(r, c)
                if item is None:
                    item = QTableWidgetItem()
                    self.table.setItem(r, c, item)
                if item.text() != text:
                    item.setText(text)
        few = [a for a in self.ctx.anchors if len(self.ctx.session.anchor_links.get(a, ())) < 3]
        n_links = sum(len(v) for v in self.ctx.session.anchor_links.values()) // 2
        self.links.setText(f"Anchor-to-anchor links with enough ranges: {n_links}"
                           + (f" (too few for {', '.join(few)})" if few else ""))

    def autopilot(self) -> None:
        if self.k < self.n_stops:
            self.run_all()
