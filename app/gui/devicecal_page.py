"""Step 2: hardware delays from pairs at a laser-measured distance (paper II-C).

For each pair the page says how far apart to put the two devices (far enough for the
received level to be in the bias model's linear regime), takes the laser reading (typed,
or from the simulator's laser), lets only those two devices range, and records until
enough DS-TWR exchanges came in. After the last pair the delays are fitted in the
background and stored in the calibration database (and, if asked, in the devices' memory).
Devices the database already knows for this configuration skip the step.
"""

from __future__ import annotations

import math
import time

from PySide6.QtWidgets import (QAbstractItemView, QCheckBox, QDoubleSpinBox, QHBoxLayout,
                               QHeaderView, QLabel, QPushButton, QTableWidget, QTableWidgetItem)

from app.core.flow import PageId
from app.gui.widgets import FlowPage, ProgressRow
from app.workflow import devicecal as dc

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
        self.record_button = QPushButton("Place, measure and record this pair" if ctx.simulated
                                         else "Record this pair")
        self.record_button.clicked.connect(self._record_clicked)
        row.addWidget(self.record_button)
        self.auto_button = QPushButton("Calibrate every pair (simulated technician)")
        self.auto_button.clicked.connect(self.run_all)
        self.auto_button.setVisible(ctx.simulated)
        row.addWidget(self.auto_button)
        row.addStretch(1)
        self.body.addLayout(row)
        row = QHBoxLayout()
        self.recalibrate = QCheckBox("Calibrate known devices again")
        self.recalibrate.toggled.connect(self._plan)
        row.addWidget(self.recalibrate)
        self.uncalibrated = QCheckBox("Go on without hardware delays")
        self.uncalibrated.toggled.connect(self._accept_uncalibrated)
        row.addWidget(self.uncalibrated)
        row.addStretch(1)
        self.body.addLayout(row)
        self.progress = ProgressRow()
        self.progress.cancelled.connect(self.cancel)
        self.body.addWidget(self.progress)
        self.pairs: list[tuple[str, str]] = []
        self.k = 0
        self.recording: tuple | None = None
        self.auto = False
        self.planned = False
        self.done_pairs: list = []
        self.fit_run = 0
        self.known: dict = {}
        self.placing = False
        ctx.hands.finished.connect(self._hands_done)
        ctx.hands.failed.connect(self._hands_failed)
        ctx.fitter.finished.connect(self._fitted)
        ctx.fitter.failed.connect(self._fit_failed)

    # --- set-up ------------------------------------------------------------------------------
    def initializePage(self) -> None:
        if not self.planned:  # once: coming back with Back and Next keeps what was recorded
            self.ctx.new_phase()
            cfg = self.ctx.radio_config
            self.distance = dc.suggested_pair_distance_m(cfg.prf_mhz, cfg.tx_power_db) if cfg else 25.0
            self._plan()
        super().initializePage()

    def _plan(self) -> None:
        ctx = self.ctx
        self.known = {} if self.recalibrate.isChecked() else ctx.known_delays()
        avoid = ctx.sim.nlos_pairs() if ctx.sim is not None else set()
        try:
            self.pairs = dc.plan_pairs(ctx.ranging, list(self.known), avoid=avoid)
        except Exception as exc:  # noqa: BLE001 - shown to the technician
            self.pairs = []
            self.instruction.setText(f"Cannot plan the pairs: {exc}")
        self.k = 0
        self.done_pairs = []
        self.planned = True
        for w in (self.record_button, self.auto_button, self.laser):
            w.setEnabled(bool(self.pairs))
        s = ctx.session
        s.calibrations = dc.calibrations(s.devices, None, self.known, {}, "")
        if not self.pairs:
            self._save(None)
        self._instruct()

    def _instruct(self) -> None:
        if self.k < len(self.pairs):
            a, b = self.pairs[self.k]
            self.instruction.setText(
                f"<b>Pair {self.k + 1} of {len(self.pairs)}:</b> put <b>{b}</b> {self.distance:g} m "
                f"from <b>{a}</b> (the received level must be below the linear-regime limit), clear "
                "line of sight, antennas facing each other. Measure the distance with the laser, "
                "type it below and press Record.")
            if not self.laser.value():
                self.laser.setValue(self.distance)
        elif self.pairs:
            self.instruction.setText("All pairs recorded. Mount the devices back in their places.")
            self.record_button.setEnabled(False)
            self.auto_button.setEnabled(False)
            self.laser.setEnabled(False)
        else:
            known = ", ".join(sorted(self.known)) or "none"
            self.instruction.setText(f"Nothing to calibrate: every device is known to the "
                                     f"calibration database for this configuration ({known}).")

    # --- one pair ----------------------------------------------------------------------------
    def run_all(self) -> None:
        """The simulated technician places, measures and records every pair in turn."""
        self.auto = True
        self._next_auto()

    def _record_clicked(self) -> None:
        if self.ctx.sim is not None:
            self._next_auto()  # the simulated technician places and measures this pair
        else:
            self.record_pair()

    def _next_auto(self) -> None:
        if self.k >= len(self.pairs) or self.recording is not None or self.ctx.sim is None:
            return
        self.placing = True
        a, b = self.pairs[self.k]
        self.busy = True
        self.progress.begin(f"placing {b} {self.distance:g} m from {a} ...")
        sim = self.ctx.sim
        self.ctx.hands.start(lambda: (sim.place_pair(a, b, self.distance), sim.laser(a, b))[1])

    def _hands_done(self, run_id: int, value) -> None:
        if (self.placing and isinstance(value, float) and self.recording is None
                and self.k < len(self.pairs)):
            self.placing = False
            self.laser.setValue(value)
            self.record_pair()

    def _hands_failed(self, run_id: int, message: str) -> None:
        self.auto = False
        self.placing = False
        self.busy = False
        self.progress.idle(f"simulator: {message}")

    def record_pair(self) -> None:
        if self.k >= len(self.pairs) or self.recording is not None:
            return
        a, b = self.pairs[self.k]
        true_m = float(self.laser.value())
        if not true_m > 0:
            self.instruction.setText("Type the laser reading first (metres).")
            return
        self.ctx.set_ranging({a, b})
        since = time.monotonic() + self.ctx.collector.settle_s
        self.recording = (a, b, true_m, since, time.monotonic())
        self.busy = True
        if not self.progress.running:
            self.progress.begin()
        self.record_button.setEnabled(False)

    def cancel(self) -> None:
        self.auto = False
        self.recording = None
        self.busy = False
        self.record_button.setEnabled(True)
        self.progress.idle("cancelled")
        self.ctx.set_ranging(None)

    def refresh(self) -> None:
        if self.recording is not None:
            a, b, true_m, since, t0 = self.recording
            ex = self.ctx.collector.snapshot()
            n = dc.pair_count(ex, a, b, since, true_m)
            need = dc.PAIR_EXCHANGES
            self.progress.set(n / need, f"pair {a}-{b} at {true_m:.3f} m: {n} of {need} exchanges")
            if n >= need:
                self._pair_done(dc.pair_recording(ex, a, b, true_m, since))
            elif time.monotonic() - t0 > 60 and n == 0:
                self.progress.idle(f"no exchanges between {a} and {b} in 60 s: are both powered?")
                self.recording = None
                self.busy = False
                self.record_button.setEnabled(True)
        self._fill_table()

    def _pair_done(self, rec) -> None:
        ok, msg = dc.regime_message(rec, self.ctx.radio_config.prf_mhz)
        self.done_pairs.append(rec)
        self.recording = None
        self.k += 1
        self.laser.setValue(0.0)
        self.record_button.setEnabled(True)
        if not ok:
            self.ctx.status_message.emit(msg)
        if self.ctx.sim is not None:
            self.ctx.hands.start(self.ctx.sim.mount, rec.b)
        if self.k < len(self.pairs):
            self._instruct()
            if self.auto:
                self._next_auto()
            else:
                self.busy = False
                self.progress.idle(f"pair {rec.a}-{rec.b} done ({rec.n} exchanges)")
        else:
            self.ctx.set_ranging(None)
            self._instruct()
            self.progress.begin("fitting the hardware delays ...")
            self.fit_run = self.ctx.fitter.start(dc.estimate, list(self.done_pairs),
                                                 self.ctx.bias_shape(),
                                                 {d: v[0] for d, v in self.known.items()},
                                                 progress=True)

    def _fitted(self, run_id: int, result) -> None:
        if run_id != self.fit_run:
            return
        self._save(result)
        self.auto = False
        self.busy = False
        flagged = "; ".join(f"pair {p.a}-{p.b} left out (laser {p.true_m:.3f} m, the others say "
                            f"{p.expected_true_m:.3f} m)" for p in result.flagged)
        self.progress.idle(f"delays fitted and stored in the database. {flagged}")

    def _fit_failed(self, run_id: int, message: str) -> None:
        if run_id == self.fit_run:
            self.busy = False
            self.auto = False
            self.progress.idle(f"the fit failed: {message}")

    def _save(self, result) -> None:
        ctx, s = self.ctx, self.ctx.session
        self.ctx.delays = result
        self.ctx.pairs = list(self.done_pairs)
        s.calibrations = dc.calibrations(s.devices, result, self.known, {}, "")
        if result is not None:
            dc.save(ctx.store, s.devices, s.calibrations, {}, clock_kind="", clock_reference="",
                    site=s.site or None, session=ctx.session_id)
        ctx.calibration_changed.emit()

    def _accept_uncalibrated(self, on: bool) -> None:
        self.ctx.session.accept_uncalibrated = bool(on)
        self.tick()

    def _fill_table(self) -> None:
        s = self.ctx.session
        devs = [d for d in s.devices if d.ranges and d.usb]
        if self.table.rowCount() != len(devs):
            self.table.setRowCount(len(devs))
        counts = {d.id: sum(1 for p in self.pairs if d.id in p) for d in devs}
        for r, d in enumerate(devs):
            c = s.calibrations.get(d.id)
            status = {"measured": "measured now", "database": "known (calibration database)",
                      "none": "to calibrate"}.get(c.source if c else "none")
            if d.id in self.known and self.recalibrate.isChecked():
                status = "to calibrate again"
            delay = "" if c is None or c.source == "none" else f"{c.delay_ns:+.3f}"
            std = "" if c is None or c.source == "none" or not math.isfinite(c.std_ns) else f"{c.std_ns:.3f}"
            for col, text in enumerate((d.id, d.role, status, delay, std, str(counts[d.id]))):
                item = self.table.item(r, col)
                if item is None:
                    item = QTableWidgetItem()
                    self.table.setItem(r, col, item)
                if item.text() != text:
                    item.setText(text)

    def autopilot(self) -> None:
        if self.pairs and self.k < len(self.pairs):
            self.run_all()
