"""Step 5: the live localization uncertainty (paper Section III-E, eq. 18, Fig. 8).

The devices keep ranging while this page is open; whenever enough new ranges have come in,
the site is solved again in the background with the survey (a new solve replaces a running
one) and the map, the ellipses and the outliers are redrawn from the newest result on the
views' timers. The installer sees where the map is bright (add an anchor there, or more
tag stops) and which links were rejected as outliers, in plain words.
"""

from __future__ import annotations

import time

import numpy as np
from PySide6.QtWidgets import (QAbstractItemView, QHBoxLayout, QHeaderView, QLabel, QPushButton,
                               QTableWidget, QTableWidgetItem, QVBoxLayout)

from app.core.site.flow import PageId
from app.gui.heatmap_view import HeatmapView
from app.gui.turns import TURNS
from app.gui.views import ElevationView
from app.gui.widgets import FlowPage, ProgressRow
from app.workflow import ranges as rg

#: Solve again when this many new exchanges arrived (and at most this often [s]).
RESOLVE_ROWS = 400
RESOLVE_EVERY_S = 2.0


class UncertaintyPage(FlowPage):
    """Heatmap, elevation, outliers and warnings, re-solved as data arrives."""

    page_id = PageId.UNCERTAINTY
    ok_text = ("The site is commissioned (the survey agrees with the ranges): press Next to "
               "check it on verification points.")

    def __init__(self, ctx, parent=None) -> None:
        super().__init__(ctx, parent)
        self.setSubTitle("Predicted error of a tag anywhere on the floor, with the anchors' "
                         "3-sigma ellipses. It updates while the devices keep ranging.")
        row = QHBoxLayout()
        self.heatmap = HeatmapView()
        row.addWidget(self.heatmap, 3)
        side = QVBoxLayout()
        self.elevation = ElevationView()
        # at the minimum window size the elevation needs the height more than the table
        # (its labels crowd; the table scrolls)
        self.elevation.setMinimumHeight(190)
        side.addWidget(self.elevation, 3)
        side.addWidget(QLabel("Rejected ranges (outliers: NLOS or reflections):"))
        self.outliers = QTableWidget(0, 3)
        self.outliers.setHorizontalHeaderLabels(("link", "range [m]", "residual [m]"))
        self.outliers.setEditTriggers(QAbstractItemView.EditTrigger.NoEditTriggers)
        self.outliers.verticalHeader().setVisible(False)
        self.outliers.horizontalHeader().setSectionResizeMode(QHeaderView.ResizeMode.Stretch)
        self.outliers.setMinimumHeight(84)
        side.addWidget(self.outliers, 1)
        self.status = QLabel("")
        self.status.setWordWrap(True)
        side.addWidget(self.status)
        row.addLayout(side, 2)
        self.body.addLayout(row, 1)
        buttons = QHBoxLayout()
        self.progress = ProgressRow()
        self.progress.cancelled.connect(self.ctx.solver.cancel)
        buttons.addWidget(self.progress, 1)
        self.resolve_button = QPushButton("Solve again now")
        self.resolve_button.clicked.connect(self.resolve)
        buttons.addWidget(self.resolve_button)
        self.plan_button = QPushButton("Floor plan ...")
        self.plan_button.setToolTip("a placement file: the image and two pixels with their "
                                    "coordinates or surveyed anchors (docs/commissioning.md)")
        self.plan_button.clicked.connect(self._browse_plan)
        buttons.addWidget(self.plan_button)
        self.more_button = QPushButton("Revisit the tag stops (simulated)")
        self.more_button.setToolTip("the simulated technician carries the tag through every "
                                    "stop once more")
        self.more_button.clicked.connect(self.revisit)
        self.more_button.setVisible(ctx.simulated)
        buttons.addWidget(self.more_button)
        self.body.addLayout(buttons)
        self.solve_run = 0
        self.solves = 0
        self.solved_rows = 0
        self.last_start = 0.0
        self.revisiting: list[int] = []
        self.current_stop: tuple | None = None
        self._texts_due = None
        ctx.solver.finished.connect(self._solved)
        ctx.solver.failed.connect(self._failed)
        ctx.solver.progressed.connect(self._progress)
        ctx.hands.finished.connect(self._moved)

    def _browse_plan(self) -> None:
        from PySide6.QtWidgets import QFileDialog

        path, _ = QFileDialog.getOpenFileName(self, "Floor-plan placement", "", "JSON (*.json)")
        if path:
            self.load_floor_plan(path)

    def load_floor_plan(self, path) -> None:
        """Place the floor plan of a placement file under the map (and in the report)."""
        from app.workflow.floorplans import load_plan as load
        from app.errors import UwbcError

        sv = self.ctx.survey_check.survey if self.ctx.survey_check is not None else None
        anchors = {d: p for d, p in zip(sv.ids, sv.xyz_m)} if sv is not None else {}
        try:
            plan = load(path, anchors)
            self.heatmap.set_floor_plan(plan)
        except UwbcError as exc:
            self.status.setText(f"Floor plan: {exc}")
            return
        self.ctx.floor_plan = plan
        self.ctx.floor_plan_path = plan.image

    def initializePage(self) -> None:
        self.active = True
        super().initializePage()
        self.resolve()

    def cleanupPage(self) -> None:
        self.active = False
        super().cleanupPage()

    def resolve(self) -> None:
        if self.ctx.survey_check is None or self.ctx.survey_check.survey is None:
            return
        self.solved_rows = len(self.ctx.collector)
        self.last_start = time.monotonic()
        self.solve_run = self.ctx.solve(surveyed=True)
        self.progress.begin(f"solve {self.solves + 1} with {self.solved_rows} exchanges")

    def _progress(self, run_id: int, f: float, text: str) -> None:
        if run_id == self.solve_run:
            self.progress.set(f, f"solve {self.solves + 1}: {text}")

    def _solved(self, run_id: int, out) -> None:
        if run_id != self.solve_run or not out.surveyed:
            return
        self.ctx.take_outcome(out)
        self.solves += 1
        res, m = out.result, out.map
        self.progress.idle(f"solve {self.solves}: {out.rows} ranges, {out.seconds:.1f} s")
        stops = res.positions_m[[k for k, r in enumerate(res.roles) if r == "tag"]]
        if m is not None:
            self.heatmap.set_map(m, stops, note=f"Solve {self.solves} at {time.strftime('%H:%M:%S')} "
                                 f"from {out.rows} ranges.",
                                 stop_ids=[k for k, r in zip(res.ids, res.roles) if r == "tag"])
            self.elevation.set_data(m.anchor_ids, m.anchors_m, stops, m.xz_axes_m, m.xz_angle_rad)
        self._texts_due = res  # shown in a turn of their own (app.gui.turns)

    def _show_texts(self, res) -> None:
        """The outliers table and the status line of a result; what did not change is left
        alone (every changed text re-lays the page out and repaints its views)."""
        ranges = [o for o in res.outliers if o.coord is None]
        if self.outliers.rowCount() != len(ranges):
            self.outliers.setRowCount(len(ranges))
        for r, o in enumerate(ranges):
            for c, text in enumerate((f"{o.from_id} - {o.to_id}", f"{o.range_m:.3f}",
                                      f"{o.residual_m:+.3f}")):
                item = self.outliers.item(r, c)
                if item is None:
                    self.outliers.setItem(r, c, QTableWidgetItem(text))
                elif item.text() != text:
                    item.setText(text)
        sig = [np.sqrt(np.diag(res.marginals_m2[k])) for k, r in enumerate(res.roles) if r == "anchor"]
        worst = np.max(np.array(sig), axis=0) if sig else np.full(3, np.nan)
        text = (f"sigma_UWB of one range {res.sigma_uwb_m:.3f} m. Worst anchor 1-sigma: "
                f"x {worst[0]:.3f}, y {worst[1]:.3f}, z {worst[2]:.3f} m "
                "(height is the least certain when anchors share a height).")
        if self.status.text() != text:
            self.status.setText(text)

    def _failed(self, run_id: int, message: str) -> None:
        if run_id == self.solve_run:
            from app.core.site.flow import ResultStatus

            self.ctx.session.result = ResultStatus(False, message, True)
            self.progress.idle(f"solve failed: {message}")

    def revisit(self) -> None:
        """The simulated technician carries the tag through every stop once more."""
        if self.ctx.sim is None or not self.ctx.tags:
            return
        self.revisiting = list(range(len(self.ctx.site.tag_path)))
        self._next_stop()

    def _next_stop(self) -> None:
        if not self.revisiting:
            return
        k = self.revisiting[0]
        self.ctx.hands.start(self.ctx.sim.tag_to_stop, self.ctx.tags[0], k)
        self._moving = k

    def _moved(self, run_id: int, value) -> None:
        k = getattr(self, "_moving", None)
        if k is None or not self.revisiting or self.revisiting[0] != k:
            return
        self._moving = None
        name = rg.stop_id(self.ctx.tags[0], k)
        self.ctx.collector.begin_stop(name, time.monotonic())
        self.current_stop = (name, time.monotonic())

    def refresh(self) -> None:
        ctx = self.ctx
        if self._texts_due is not None and TURNS.take(self):
            res, self._texts_due = self._texts_due, None
            self._show_texts(res)
        if self.current_stop is not None:
            name, t0 = self.current_stop
            if time.monotonic() - t0 > ctx.stop_seconds / ctx.speed + ctx.collector.settle_s:
                ctx.collector.end_stop(time.monotonic())
                self.current_stop = None
                self.revisiting.pop(0)
                self._next_stop()
        grown = len(ctx.collector) - self.solved_rows
        if (not ctx.solver.busy and grown >= RESOLVE_ROWS
                and time.monotonic() - self.last_start > RESOLVE_EVERY_S and getattr(self, "active", False)):
            self.resolve()

    @property
    def settled(self) -> bool:
        """At least two solves with the survey since the page opened (the map has updated)."""
        return self.solves >= 2

    def autopilot(self) -> None:
        if not self.revisiting:
            self.revisit()
