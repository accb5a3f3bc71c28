"""Step 6: verification points: the site's accuracy measured (app.workflow.verify).

The technician tape-measures a few points on the floor, loads them (``id,x,y,z[,std_m]``),
and puts the tag on each; the tag is located with the anchors' uncertainty (paper eq. 17)
and its error compared with the 3-sigma predicted there. On a simulated site the simulated
technician carries the tag. At least 90 % of the points must lie inside their 3-sigma for
the site to be accepted.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from PySide6.QtGui import QColor
from PySide6.QtWidgets import (QAbstractItemView, QCheckBox, QFileDialog, QHBoxLayout,
                               QHeaderView, QLabel, QPushButton, QTableWidget, QTableWidgetItem)

from app.core.site.flow import PageId
from app.errors import UwbcError
from app.gui.widgets import FlowPage, ProgressRow
from app.workflow import verify

#: After a point's dwell, its ranges are looked for this often [s] (a gateway delivers late).
DATA_LOOK_S = 0.5

HEADER = ("point", "x [m]", "y [m]", "z [m]", "measured x, y, z [m]", "error horiz. [m]",
          "error 3-D [m]", "predicted 3σ horiz. [m]", "verdict")
FAIL = QColor("#ffcdd2")


def autopilot_points(site) -> verify.Points:
    """The simulated technician's points: between the tag stops, inside the anchors' box."""
    anchors = np.array([d.position_m for d in site.devices if d.role == "anchor"])
    lo, hi = anchors[:, :2].min(0) + 1.0, anchors[:, :2].max(0) - 1.0
    stops = np.array(site.tag_path, dtype=float).reshape(-1, 3)
    pts = stops.copy()
    pts[:, :2] = np.clip(stops[:, :2] + np.array([0.8, 0.6]), lo, hi)
    ids = tuple(f"P{k + 1}" for k in range(len(pts)))
    return verify.Points(ids, pts, np.full(len(pts), verify.TAPE_STD_M), "<technician>")


class VerifyPage(FlowPage):
    """The points, the tag on each, and measured against predicted error."""

    page_id = PageId.VERIFY
    ok_text = "Verified: press Next to export (the report includes the points)."

    def __init__(self, ctx, parent=None) -> None:
        super().__init__(ctx, parent)
        self.setSubTitle("Put the tag on a few tape-measured points: each is located and its "
                         "error compared with the 3-sigma predicted there.")
        self.table = QTableWidget(0, len(HEADER))
        self.table.setHorizontalHeaderLabels(HEADER)
        self.table.setEditTriggers(QAbstractItemView.EditTrigger.NoEditTriggers)
        # each column as wide as its header and its cells (nine of them do not fit in equal
        # shares of a 1000 px window); the verdict takes what is left
        header = self.table.horizontalHeader()
        header.setSectionResizeMode(QHeaderView.ResizeMode.ResizeToContents)
        header.setStretchLastSection(True)
        self.body.addWidget(self.table, 1)
        row = QHBoxLayout()
        load = QPushButton("Load points CSV ...")
        load.clicked.connect(self._browse)
        row.addWidget(load)
        self.measure_button = QPushButton("Put the tag on every point (simulated technician)"
                                          if ctx.simulated else "Record the tag on the next point")
        self.measure_button.clicked.connect(self.measure)
        row.addWidget(self.measure_button)
        self.progress = ProgressRow()
        self.progress.cancelled.connect(self.cancel)
        row.addWidget(self.progress, 1)
        self.body.addLayout(row)
        self.skip = QCheckBox("go on without verification points (the accuracy stays predicted)")
        self.skip.toggled.connect(self._skip)
        self.body.addWidget(self.skip)
        self.accept_failed = QCheckBox("go on to the export although points failed (the report "
                                       "says NOT ACCEPTED)")
        self.accept_failed.toggled.connect(self._accept_failed)
        self.body.addWidget(self.accept_failed)
        self.summary = QLabel("")
        self.summary.setWordWrap(True)
        self.body.addWidget(self.summary)
        self.points: verify.Points | None = None
        self.queue: list[int] = []
        self.current: tuple | None = None
        self._moving: int | None = None
        self.checks: list = []
        #: The background run locating the tag on the points (0: none).
        self.check_run = 0
        ctx.hands.finished.connect(self._placed)
        ctx.fitter.finished.connect(self._checked)
        ctx.fitter.failed.connect(self._check_failed)

    # --- input ---------------------------------------------------------------------------
    def _browse(self) -> None:
        path, _ = QFileDialog.getOpenFileName(self, "Verification points", str(Path.cwd()),
                                              "CSV (*.csv)")
        if path:
            self.load(path)

    def load(self, path) -> None:
        try:
            self.set_points(verify.read_points(path))
        except UwbcError as exc:
            self.summary.setText(f"<span style='color:#b71c1c'>{exc}</span>")

    def set_points(self, points: verify.Points) -> None:
        self.points, self.checks = points, []
        self.ctx.session.verification = None
        self.table.setRowCount(len(points.ids))
        for r, (p, xyz) in enumerate(zip(points.ids, points.xyz_m)):
            for c, text in enumerate((p, *(f"{v:.3f}" for v in xyz))):
                self.table.setItem(r, c, QTableWidgetItem(text))
        self.summary.setText(f"{len(points.ids)} points from {points.source}.")

    def _skip(self, on: bool) -> None:
        self.ctx.session.skip_verification = on

    def _accept_failed(self, on: bool) -> None:
        self.ctx.session.accept_failed_verification = on

    # --- the tag on each point -------------------------------------------------------------
    def measure(self) -> None:
        ctx = self.ctx
        if self.points is None or ctx.aligned is None or not ctx.tags or ctx.sim is None:
            if ctx.sim is None:
                self.summary.setText("With real devices: put the tag on each point and record "
                                     "it with uwbc commission --verify (not in this window yet).")
            return
        self.queue = list(range(len(self.points.ids)))
        self.busy = True
        self.measure_button.setEnabled(False)
        self._next()

    def _next(self) -> None:
        if not self.queue:
            self._finish()
            return
        k = self.queue[0]
        self._moving = k
        self.progress.begin(f"tag to point {self.points.ids[k]}")
        self.ctx.hands.start(self.ctx.sim.place_tag, self.ctx.tags[0], self.points.xyz_m[k])

    def _placed(self, run_id: int, value) -> None:
        k = self._moving
        if k is None or not self.queue or self.queue[0] != k:
            return
        self._moving = None
        name = verify.stop_name(self.ctx.tags[0], self.points.ids[k])
        self.ctx.collector.begin_stop(name, time.monotonic())
        self.current = (k, time.monotonic())
        self._looked = 0.0

    def refresh(self) -> None:
        if self.current is None:
            return
        k, t0 = self.current
        ctx = self.ctx
        dwell = ctx.stop_seconds / ctx.speed + ctx.collector.settle_s
        elapsed = time.monotonic() - t0
        self.progress.set(elapsed / dwell, f"tag on point {self.points.ids[k]}")
        if elapsed <= dwell:
            return
        # after the dwell, until the point's ranges are in (a gateway delivers them late),
        # or the timeout: then it is located with what came (or named as not located)
        name = verify.stop_name(ctx.tags[0], self.points.ids[k])
        now = time.monotonic()
        if elapsed <= dwell + ctx.steps.options.timeout_s:
            if now - self._looked < DATA_LOOK_S:
                return
            self._looked = now
            if not verify.point_has_data(ctx.collector.snapshot(), name, ctx.anchors, ctx.tags[0]):
                return
        ctx.collector.end_stop(time.monotonic())
        self.current = None
        self.queue.pop(0)
        self._next()

    def _finish(self) -> None:
        """Every point recorded: locate the tag on each in the background (never on this
        thread); :meth:`_checked` shows the result."""
        ctx = self.ctx
        out = ctx.aligned
        self.progress.set(1.0, "locating the tag on every point ...")
        self.check_run = ctx.fitter.start(verify.check_all, out.result, ctx.collector.snapshot(),
                                          dict(ctx.session.calibrations), ctx.bias_shape(),
                                          list(ctx.anchors), ctx.tags[0], self.points,
                                          out.sigma_one_m)

    def _checked(self, run_id: int, checks) -> None:
        if run_id != self.check_run or run_id == 0:
            return
        self.check_run = 0
        ctx = self.ctx
        self.checks = checks
        ctx.verification = self.checks
        ctx.session.verification = tuple((c.id, c.passed) for c in self.checks)
        for r, c in enumerate(self.checks):
            cells = (", ".join(f"{v:.3f}" for v in c.measured_m), f"{c.error_h_m:.3f}",
                     f"{c.error_3d_m:.3f}", f"{c.sigma3_h_m:.3f}",
                     "pass" if c.passed else f"FAIL {c.note}".strip())
            for j, text in enumerate(cells):
                item = QTableWidgetItem(text)
                if not c.passed:
                    item.setBackground(FAIL)
                self.table.setItem(r, 4 + j, item)
        self.summary.setText(verify.summary(self.checks))
        self.progress.idle(verify.summary(self.checks))
        self.busy = False
        self.measure_button.setEnabled(True)
        self.tick()

    def _check_failed(self, run_id: int, message: str) -> None:
        if run_id != self.check_run or run_id == 0:
            return
        self.check_run = 0
        self.summary.setText(f"<span style='color:#b71c1c'>The points could not be located: "
                             f"{message}</span>")
        self.progress.idle("locating the points failed")
        self.busy = False
        self.measure_button.setEnabled(True)

    def cancel(self) -> None:
        if self.current is not None:
            self.ctx.collector.end_stop(time.monotonic())
        if self.check_run:
            self.ctx.fitter.cancel()
            self.check_run = 0
        self.queue, self.current, self._moving = [], None, None
        self.busy = False
        self.measure_button.setEnabled(True)
        self.progress.idle("cancelled")

    def autopilot(self) -> None:
        if self.ctx.site is None:
            self.skip.setChecked(True)
            return
        if self.points is None:
            self.set_points(autopilot_points(self.ctx.site))
        if not self.queue and not self.check_run and self.ctx.session.verification is None:
            self.measure()
