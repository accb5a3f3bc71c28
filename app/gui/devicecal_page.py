"""Step 2: hardware delays from pairs at a laser-measured distance (paper II-C).

The procedure is :class:`app.workflow.steps.DeviceCalStep` (the same as ``uwbc
commission``'s); this page renders it and forwards the technician's input. For each pair it
says how far apart to put the two devices, takes the laser reading (typed, or from the
simulator's laser), and shows the recording over every pair, with each device marked done
when its last pair is recorded. A reading far off the suggested distance is questioned
before it is used. The delays are fitted in the background and stored in the database.
"""

from __future__ import annotations

import math
import time

from PySide6.QtWidgets import (QAbstractItemView, QCheckBox, QDoubleSpinBox, QHBoxLayout,
                               QHeaderView, QLabel, QPushButton, QTableWidget, QTableWidgetItem)

from app.core.site.flow import PageId
from app.gui.stepdriver import StepRunner
from app.gui.widgets import FlowPage, ProgressRow
from app.workflow.steps import DeviceCalStep

COLUMNS = ("device", "role", "status", "hardware delay [ns]", "std [ns]", "pairs")


class DeviceCalPage(FlowPage):
    """Pairs, the laser reading, the recording and the fitted delays."""

    page_id = PageId.DEVICE_CAL
    ok_text = "Every device has its hardware delay: press Next for the topology discovery."

    def __init__(self, ctx, parent=None) -> None:
        super().__init__(ctx, parent)
        self.setSubTitle("Each pair: two devices at a laser-measured distance, clear line of "
                         "sight, same orientation. Three devices ranging to each other fix every "
                         "delay; each further device is checked against two calibrated ones.")
        self.table = QTableWidget(0, len(COLUMNS))
        self.table.setHorizontalHeaderLabels(COLUMNS)
        self.table.setEditTriggers(QAbstractItemView.EditTrigger.NoEditTriggers)
        self.table.verticalHeader().setVisible(False)
        header = self.table.horizontalHeader()
        header.setSectionResizeMode(QHeaderView.ResizeMode.ResizeToContents)
        header.setSectionResizeMode(COLUMNS.index("status"), QHeaderView.ResizeMode.Stretch)
        self.body.addWidget(self.table, 1)
        self.instruction = QLabel("")
        self.instruction.setObjectName("instruction")
        self.instruction.setWordWrap(True)
        self.body.addWidget(self.instruction)
        row = QHBoxLayout()
        row.addWidget(QLabel("Laser reading:"))
        self.laser = QDoubleSpinBox()
        self.laser.setRange(0.0, 200.0)
        self.laser.setDecimals(3)
        self.laser.setSuffix(" m")
        self.laser.setSingleStep(0.001)
        row.addWidget(self.laser)
        self.record_button = QPushButton("Place and record this pair" if ctx.simulated
                                         else "Record this pair")
        self.record_button.clicked.connect(self._record_clicked)
        row.addWidget(self.record_button)
        self.confirm_button = QPushButton("Use this reading")
        self.confirm_button.setToolTip("the reading is far from the suggested distance; use it anyway")
        self.confirm_button.clicked.connect(lambda: self._record_clicked(confirmed=True))
        self.confirm_button.setVisible(False)
        row.addWidget(self.confirm_button)
        self.auto_button = QPushButton("Calibrate every pair (simulated)")
        self.auto_button.setToolTip("the simulated technician places, measures and records "
                                    "every pair in turn")
        self.auto_button.clicked.connect(self.run_all)
        self.auto_button.setVisible(ctx.simulated)
        row.addWidget(self.auto_button)
        row.addStretch(1)
        self.body.addLayout(row)
        options = QHBoxLayout()
        self.recalibrate = QCheckBox("Calibrate known devices again")
        self.recalibrate.toggled.connect(self._plan)
        options.addWidget(self.recalibrate)
        self.uncalibrated = QCheckBox("Go on without hardware delays")
        self.uncalibrated.toggled.connect(self._accept_uncalibrated)
        options.addWidget(self.uncalibrated)
        options.addStretch(1)
        self.body.addLayout(options)
        self.progress = ProgressRow()
        self.progress.cancelled.connect(self.cancel)
        self.body.addWidget(self.progress)
        self.step = DeviceCalStep(ctx.steps)
        self.runner = StepRunner(ctx, self.step, ctx.fitter, self)
        self.runner.message.connect(self._message)
        self.runner.changed.connect(self.tick)

    # --- what the page shows of the step -------------------------------------------------------
    @property
    def pairs(self) -> list[tuple[str, str]]:
        return self.step.pairs

    @property
    def k(self) -> int:
        return self.step.k

    def initializePage(self) -> None:
        if not self.step.started:  # once: coming back with Back and Next keeps what was recorded
            self.ctx.new_phase()
            self.runner.start()
            self._after_plan()
        super().initializePage()

    def _plan(self) -> None:
        if not self.step.started or self.step.recording is not None:
            return
        self.step.done = False
        self.step.failed = ""
        self.step.plan(recalibrate=self.recalibrate.isChecked())
        self._after_plan()

    def _after_plan(self) -> None:
        for w in (self.record_button, self.auto_button, self.laser):
            w.setEnabled(bool(self.step.todo))
        self._instruct()

    def _instruct(self) -> None:
        if self.step.k != getattr(self, "_shown_k", None):  # a new pair: suggest its distance
            self._shown_k = self.step.k
            self.laser.setValue(0.0)
        self.instruction.setText(self.step.instruction())
        if self.step.current is not None and not self.laser.value():
            self.laser.setValue(self.step.distance_m)
        done = not self.step.todo
        self.record_button.setEnabled(not done and self.step.recording is None)
        self.auto_button.setEnabled(not done)
        self.laser.setEnabled(not done)

    def _message(self, level: str, text: str) -> None:
        if level == "question":
            self.instruction.setText(f"<b>Check:</b> {text}")
            self.confirm_button.setVisible("times the suggested" in text)

    # --- the technician's input ----------------------------------------------------------------
    def run_all(self) -> None:
        """The simulated technician places, measures and records every pair in turn."""
        self.runner.auto = True
        self.runner.simulate_request()
        self.progress.begin("the simulated technician places the pairs ...")

    def _record_clicked(self, confirmed: bool = False) -> None:
        self.confirm_button.setVisible(False)
        if self.ctx.sim is not None and not confirmed:
            self.runner.simulate_request()  # the simulated technician places and measures
            self.progress.begin("placing the pair ...")
        else:
            self.record_pair(confirmed=confirmed)

    def record_pair(self, confirmed: bool = False) -> None:
        """The pair is in place and the laser reading typed: record it."""
        self.step.hands_done(time.monotonic(), float(self.laser.value()), confirmed=confirmed)
        if self.step.recording is not None and not self.progress.running:
            self.progress.begin()
        self.runner.pump()

    def cancel(self) -> None:
        self.runner.cancel()
        self.step.resume_after_cancel()
        self.progress.idle("cancelled")

    def _accept_uncalibrated(self, on: bool) -> None:
        self.ctx.session.accept_uncalibrated = bool(on)
        self.tick()

    # --- the timer -----------------------------------------------------------------------------
    def refresh(self) -> None:
        step = self.step
        self.runner.pump()
        self.busy = step.recording is not None or step.fitting or self.runner.pending
        if step.started:
            f, text = step.progress
            if self.busy or step.recording is not None:
                if not self.progress.running:
                    self.progress.begin()
                self.progress.set(f, text)
            elif self.progress.running:
                self.progress.set(f, text)
                self.progress.idle(step.failed or text)
            if step.recording is None and not self.confirm_button.isVisible():
                self._instruct()
        self._fill_table()

    def _fill_table(self) -> None:
        s = self.ctx.session
        devs = [d for d in s.devices if d.ranges and d.usb]
        if self.table.rowCount() != len(devs):
            self.table.setRowCount(len(devs))
        pairs = self.step.pairs
        recorded = {(p.a, p.b) for p in self.step.recorded}
        for r, d in enumerate(devs):
            mine = [p for p in pairs if d.id in p]
            have = sum(1 for p in mine if p in recorded)
            c = s.calibrations.get(d.id)
            if c is not None and c.source in ("measured", "database"):
                status = {"measured": "measured now",
                          "database": "known (calibration database)"}[c.source]
            elif mine and have == len(mine):
                status = "pairs done"
            elif mine:
                status = f"recording ({have} of {len(mine)} pairs)" if have else "to calibrate"
            else:
                status = "to calibrate"
            if d.id in self.step.known and self.recalibrate.isChecked() and mine:
                status = "to calibrate again" if have < len(mine) else status
            delay = "" if c is None or c.source == "none" else f"{c.delay_ns:+.3f}"
            std = "" if c is None or c.source == "none" or not math.isfinite(c.std_ns) else f"{c.std_ns:.3f}"
            for col, text in enumerate((d.id, d.role, status, delay, std, f"{have} of {len(mine)}")):
                item = self.table.item(r, col)
                if item is None:
                    item = QTableWidgetItem()
                    self.table.setItem(r, col, item)
                if item.text() != text:
                    item.setText(text)

    def autopilot(self) -> None:
        if self.step.todo:
            self.run_all()
