"""Step 3: topology discovery (paper Section III-B): the tag carried to several stops.

The procedure is :class:`app.workflow.steps.TopologyStep` (the same as ``uwbc
commission``'s: one rule for the end of a stop, the clock offsets at the end); this page
renders it and forwards the technician's input. After each stop the topology is solved in
the background (a new solve replaces a running one) and drawn: anchors and stops in the
relative frame, the ranging graph coloured by each link's residual (eq. 15).
"""

from __future__ import annotations

import time

import numpy as np
from PySide6.QtWidgets import (QAbstractItemView, QCheckBox, QDoubleSpinBox, QHBoxLayout,
                               QHeaderView, QLabel, QPushButton, QTableWidget, QTableWidgetItem,
                               QVBoxLayout)

from app.core.site.flow import MIN_PARTNERS, MIN_TAG_STOPS, PageId, ResultStatus
from app.errors import UwbcError
from app.gui.stepdriver import StepRunner
from app.gui.views import FloorPlanView
from app.gui.widgets import FlowPage, ProgressRow
from app.workflow import solver
from app.workflow.steps import TopologyStep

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
        left = QVBoxLayout()
        self.plan = FloorPlanView("Discovered topology (relative frame, before alignment)")
        left.addWidget(self.plan, 1)
        self.plan_note = QLabel("")
        self.plan_note.setWordWrap(True)
        self.plan_note.setObjectName("note")
        left.addWidget(self.plan_note)
        row.addLayout(left, 3)
        self._plan_key: tuple | None = None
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
        tripod = QHBoxLayout()
        self.tripod = QCheckBox("The tag rides on a tripod at")
        self.tripod.setToolTip(
            "Every tag stop at this height (+-2 cm) in the survey's frame, as --tag-height: "
            "with all stops at one height the anchors' heights are otherwise ambiguous. Used "
            "once the survey aligns the anchors.")
        self.tripod_height = QDoubleSpinBox()
        self.tripod_height.setRange(0.05, 20.0)
        self.tripod_height.setDecimals(2)
        self.tripod_height.setSingleStep(0.05)
        self.tripod_height.setValue(1.50)
        self.tripod_height.setSuffix(" m")
        self.tripod_height.setEnabled(False)
        tripod.addWidget(self.tripod)
        tripod.addWidget(self.tripod_height)
        tripod.addStretch(1)
        side.addLayout(tripod)
        self.tripod.toggled.connect(self._tripod_changed)
        self.tripod_height.valueChanged.connect(self._tripod_changed)
        row.addLayout(side, 2)
        self.body.addLayout(row, 1)
        buttons = QHBoxLayout()
        self.instruction = QLabel("")
        self.instruction.setObjectName("instruction")
        self.instruction.setWordWrap(True)
        buttons.addWidget(self.instruction, 1)
        self.record_button = QPushButton("Carry the tag and record" if ctx.simulated
                                         else "The tag is at the stop: record")
        self.record_button.clicked.connect(self._record_clicked)
        buttons.addWidget(self.record_button)
        self.finish_button = QPushButton("No more stops")
        self.finish_button.setToolTip("end the tag stops; the clock offsets are measured next")
        self.finish_button.clicked.connect(self.no_more_stops)
        self.finish_button.setVisible(not ctx.simulated)
        buttons.addWidget(self.finish_button)
        self.auto_button = QPushButton("Record every stop (simulated)")
        self.auto_button.setToolTip("the simulated technician carries the tag to every stop")
        self.auto_button.clicked.connect(self.run_all)
        self.auto_button.setVisible(ctx.simulated)
        buttons.addWidget(self.auto_button)
        self.body.addLayout(buttons)
        self.progress = ProgressRow()
        self.progress.cancelled.connect(self.cancel)
        self.body.addWidget(self.progress)
        stops = list(range(len(ctx.site.tag_path))) if ctx.site is not None else None
        self.step = TopologyStep(ctx.steps, stops)
        self.runner = StepRunner(ctx, self.step, ctx.fitter, self)
        self.runner.changed.connect(self.tick)
        self.solve_run = 0
        self.solves = 0
        self.solved_stops = 0
        ctx.solver.finished.connect(self._solved)
        ctx.solver.failed.connect(self._solve_failed)
        ctx.solver.progressed.connect(self._solve_progress)
        ctx.result_changed.connect(self._result_changed)
        self.show_floor_plan()

    def _tripod_changed(self, *args) -> None:
        on = self.tripod.isChecked()
        self.tripod_height.setEnabled(on)
        self.ctx.set_tag_height(self.tripod_height.value() if on else None)

    @property
    def n_stops(self) -> int:
        return len(self.ctx.site.tag_path) if self.ctx.site is not None else 0

    @property
    def k(self) -> int:
        return len(self.step.recorded)

    @property
    def clocks_done(self) -> bool:
        return self.step.clocks_done

    def show_floor_plan(self) -> None:
        """The floor plan under the relative topology once the survey has aligned the anchors:
        placed through the anchors' aligned and relative positions (the alignment's inverse);
        the note under the view says why it is not shown yet."""
        from app.core.site.floorplan import in_frame, rigid_xy

        ctx = self.ctx
        plan, aligned, rel = ctx.floor_plan, ctx.aligned, ctx.topology
        key = (id(plan), id(aligned), id(rel))
        if key == self._plan_key:
            return
        self._plan_key = key
        shown, note = None, ""
        if plan is None:
            note = ("Floor plan: none loaded. Load one on the uncertainty page; it is shown "
                    "here too once the survey has aligned the anchors.")
        elif aligned is None or rel is None or not aligned.result.success:
            note = ("Floor plan: cannot be shown here yet. This view is in the ranges' own "
                    "frame; the plan is placed here once the survey has aligned the anchors.")
        elif aligned.acceptance is not None and not aligned.acceptance.ok:
            note = ("Floor plan: not shown here. The survey contradicts the ranges (uncertainty "
                    "page), so the alignment that would place it is not trusted.")
        else:
            a, r = aligned.result, rel.result
            ids = [d for d, role in zip(a.ids, a.roles) if role == "anchor" and d in r.ids]
            world = np.array([a.position(d)[:2] for d in ids]).reshape(-1, 2)
            here = np.array([r.position(d)[:2] for d in ids]).reshape(-1, 2)
            try:
                m = rigid_xy(world, here)
                shown = in_frame(plan, world, here)
                self.plan.set_floor_plan(shown)
            except (ValueError, UwbcError) as exc:
                shown, note = None, f"Floor plan: cannot be shown here ({exc})."
            else:
                rms = float(np.sqrt(np.mean(np.sum((world @ m[:, :2].T + m[:, 2] - here) ** 2, 1))))
                note = (f"Floor plan placed in this frame through the alignment with the survey "
                        f"({len(ids)} anchors, {rms:.3f} m rms).")
        if shown is None:
            self.plan.set_floor_plan(None)
        self.plan_note.setText(note)

    def _result_changed(self, _surveyed: bool) -> None:
        self.show_floor_plan()

    def showEvent(self, event) -> None:  # noqa: N802 - Qt's name
        super().showEvent(event)
        self.show_floor_plan()  # a plan loaded on a later page, then Back

    def initializePage(self) -> None:
        if not self.step.started:  # once: the devices are mounted; a new phase of data
            self.runner.start()
        super().initializePage()

    # --- the technician's input ----------------------------------------------------------------
    def run_all(self) -> None:
        self.runner.auto = True
        self.runner.simulate_request()

    def _record_clicked(self) -> None:
        if self.ctx.sim is not None:
            self.runner.simulate_request()  # the simulated technician carries the tag there
        else:
            self.record_stop()

    def record_stop(self) -> None:
        """The tag is at the stop: record there."""
        self.step.hands_done(time.monotonic())
        self.runner.pump()

    def no_more_stops(self) -> None:
        self.step.no_more_stops(time.monotonic())
        self.runner.pump()

    def cancel(self) -> None:
        self.runner.cancel()
        self.step.resume_after_cancel(time.monotonic())
        self.progress.idle("cancelled")

    # --- the timer -----------------------------------------------------------------------------
    def refresh(self) -> None:
        step = self.step
        self.runner.pump()
        recording = step.current is not None
        solving = self.ctx.solver.busy or step.solve_wanted > self.solved_stops
        # Next waits for the step's end (the clock offsets) and the newest topology solve
        self.busy = step.started and (not step.done or recording or self.runner.pending or solving)
        f, text = step.progress
        if recording:
            if not self.progress.running:
                self.progress.begin(text)
            self.progress.set(f, text)
        elif self.progress.running:
            self.progress.idle(f"{step.recorded[-1]} recorded" if step.recorded else "")
        if step.solve_wanted > self.solved_stops and not self.ctx.solver.busy:
            self.solved_stops = step.solve_wanted
            self.solve()
        if self.runner.auto and not step.todo:
            self.runner.auto = False
        text = step.instruction()
        if step.stops is None and len(step.recorded) >= MIN_TAG_STOPS and step.todo:
            text += " Press <b>No more stops</b> when the area is covered."
        if self.instruction.text() != text:
            self.instruction.setText(text)
        self.record_button.setEnabled(step.started and bool(step.todo) and not recording
                                      and not self.runner.pending)
        self.finish_button.setEnabled(step.started and not recording and len(step.recorded)
                                      >= MIN_TAG_STOPS and not step.done)
        self.auto_button.setEnabled(bool(step.todo) and not self.runner.auto)
        self._fill(self.ctx.session.stops)
        self.show_floor_plan()

    def solve(self) -> None:
        """Solve the topology from what was recorded, in the background (drawn when done)."""
        self.solve_run = self.ctx.solve(surveyed=False)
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
        self.tick()

    def _solve_failed(self, run_id: int, message: str) -> None:
        if run_id == self.solve_run:
            self.ctx.session.topology = ResultStatus(False, message, False)
            self.solve_label.setText(f"The topology could not be solved yet: {message}")

    def _fill(self, stops) -> None:
        items = sorted(stops.values(), key=lambda s: s.index)
        if self.table.rowCount() != len(items):
            self.table.setRowCount(len(items))
        need = self.ctx.steps.options.min_ranges_per_link
        for r, st in enumerate(items):
            cells = (st.id, f"{st.anchors_with(need)} of {len(self.ctx.anchors)}",
                     str(sum(n for _, n in st.ranges_per_anchor)))
            for c, text in enumerate(cells):
                item = self.table.item(r, c)
                if item is None:
                    item = QTableWidgetItem()
                    self.table.setItem(r, c, item)
                if item.text() != text:
                    item.setText(text)
        links = self.ctx.session.anchor_links
        few = [a for a in self.ctx.anchors if len(links.get(a, ())) < MIN_PARTNERS]
        n_links = sum(len(v) for v in links.values()) // 2
        text = (f"Anchor-to-anchor links with enough ranges: {n_links}"
                + (f" (too few for {', '.join(few)})" if few else ""))
        if self.links.text() != text:
            self.links.setText(text)

    def autopilot(self) -> None:
        if self.step.todo:
            self.run_all()
