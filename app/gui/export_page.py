"""Step 6: the anchor coordinates, the map and the result, into files and the database.

The procedure is :class:`app.workflow.steps.ExportStep`; the nine files, the PNG, the
database records, verification.csv and report.pdf are written in the background runner, so
the window never freezes.
"""

from __future__ import annotations

import html
from pathlib import Path

from PySide6.QtCore import Qt
from PySide6.QtWidgets import (QCheckBox, QFileDialog, QGridLayout, QHBoxLayout, QLabel,
                               QLineEdit, QPushButton)

from app.core.site.flow import PageId
from app.gui.heatmap_image import render_png
from app.gui.report import export_extras
from app.gui.stepdriver import StepRunner
from app.gui.widgets import FlowPage
from app.workflow import devicecal as dc
from app.workflow.steps import ExportStep

CHOICES = (("anchors_csv", "anchor coordinates, CSV (id,x,y,z,sigma_x,sigma_y,sigma_z)"),
           ("anchors_json", "anchor coordinates, JSON"),
           ("anchors_lps_yaml", "anchor coordinates, Loco Positioning System YAML"),
           ("heatmap_csv", "uncertainty map, CSV (x,y,sigma3_m)"),
           ("heatmap_png", "uncertainty map, PNG picture"),
           ("result", "the full result, JSON (positions, covariances, outliers, warnings)"),
           ("ranges", "the ranges the solve used, CSV"),
           ("device_calibration", "device calibration, CSV"),
           ("pairs", "hardware-delay pair measurements, CSV"))


class ExportPage(FlowPage):
    """Where to write, what to write, and what was written."""

    page_id = PageId.EXPORT
    ok_text = "Exported. Press Finish to close the wizard."

    def __init__(self, ctx, parent=None) -> None:
        super().__init__(ctx, parent)
        self.setSubTitle("The calibrations are already in the database; the commissioning result "
                         "is stored there too when you export.")
        row = QHBoxLayout()
        row.addWidget(QLabel("Folder:"))
        self.folder = QLineEdit(str(ctx.export_dir or Path.cwd() / "commissioning"))
        row.addWidget(self.folder, 1)
        browse = QPushButton("Browse ...")
        browse.clicked.connect(self._browse)
        row.addWidget(browse)
        self.body.addLayout(row)
        grid = QGridLayout()
        self.boxes = {}
        for k, (key, text) in enumerate(CHOICES):
            box = QCheckBox(text)
            box.setChecked(True)
            self.boxes[key] = box
            grid.addWidget(box, k // 2, k % 2)
        self.body.addLayout(grid)
        self.to_devices = QCheckBox("also store each calibrated device's coefficients in its own "
                                    "memory (delay, clock offset, bias shape, antenna delay)")
        self.body.addWidget(self.to_devices)
        self.step = ExportStep(ctx.steps, site=ctx.site, renderer=render_png)
        self.runner = StepRunner(ctx, self.step, ctx.fitter, self)
        self.runner.changed.connect(self._exported)
        #: The background run writing verification.csv and report.pdf (0: none).
        self.extras_run = 0
        ctx.fitter.finished.connect(self._extras_written)
        ctx.fitter.failed.connect(self._extras_failed)
        self.folder_path = Path(self.folder.text())
        self.export_button = QPushButton("Export")
        self.export_button.clicked.connect(self.export)
        self.body.addWidget(self.export_button, 0, Qt.AlignmentFlag.AlignLeft)
        self.report = QLabel("")
        self.report.setWordWrap(True)
        self.report.setTextFormat(Qt.TextFormat.RichText)
        self.body.addWidget(self.report, 1)
        self._files: dict = {}
        ctx.over_air_done.connect(self._over_air_done)

    def _browse(self) -> None:
        path = QFileDialog.getExistingDirectory(self, "Export folder", self.folder.text())
        if path:
            self.folder.setText(path)

    def export(self) -> None:
        """Write the files and the database records in the background (never on this thread)."""
        ctx = self.ctx
        out = ctx.aligned
        if out is None or out.map is None:
            self.report.setText("<span style='color:#b71c1c'>No aligned result to export yet.</span>")
            return
        if self.runner.pending or self.extras_run:
            return
        ctx.steps.solve = out
        self.folder_path = Path(self.folder.text()).expanduser()
        which = [k for k, box in self.boxes.items() if box.isChecked()]
        acc = ctx.session.acceptance
        self.step.extra = {"acceptance": acc.to_dict()} if acc is not None else None
        self.step.export(self.folder_path, which)
        self.export_button.setEnabled(False)
        self.report.setText(f"writing to {html.escape(str(self.folder_path))} ...")
        self.runner.pump()
        self.tick()

    def _exported(self) -> None:
        ctx, step = self.ctx, self.step
        self.export_button.setEnabled(True)
        if step.failed:
            self.report.setText("<span style='color:#b71c1c'>Export failed: "
                                f"{html.escape(step.failed)}</span>")
            step.failed = ""
            return
        if not step.done or self.extras_run:
            return
        # verification.csv and report.pdf (the report is drawn with Qt's PDF writer) are
        # written in the background too; :meth:`_extras_written` finishes the export
        self.export_button.setEnabled(False)
        self.extras_run = ctx.fitter.start(export_extras, ctx, self.folder_path, dict(step.files))

    def _extras_failed(self, run_id: int, message: str) -> None:
        if run_id != self.extras_run or run_id == 0:
            return
        self.extras_run = 0
        self.export_button.setEnabled(True)
        self.report.setText(f"<span style='color:#b71c1c'>Export failed: {html.escape(message)}"
                            "</span>")

    def _extras_written(self, run_id: int, extra) -> None:
        if run_id != self.extras_run or run_id == 0:
            return
        self.extras_run = 0
        ctx = self.ctx
        files = dict(self.step.files)
        files.update(extra)
        if ctx.radio_only and ctx.write_over_air(self.folder_path):
            # a gateway site: exported once every radio-only device holds what it should
            self._files = files
            self.report.setText("Files written. Writing each radio-only device's position and "
                                "calibration over the air through the gateway, and reading them "
                                "back ...")
            self.tick()
            return
        self.export_button.setEnabled(True)
        self._finish(files)

    def _over_air_done(self) -> None:
        files = dict(self._files)
        files["over_air"] = self.folder_path / "over_air.csv"
        self.export_button.setEnabled(True)
        self._finish(files)

    def _finish(self, files: dict) -> None:
        ctx = self.ctx
        ctx.session.exported = tuple(str(p) for p in files.values())
        written = self._write_devices() if self.to_devices.isChecked() else []
        items = "".join(f"<li>{html.escape(Path(p).name)}</li>" for p in files.values())
        devices = (f"<br>Calibration records sent to {', '.join(written)}; each device's answer "
                   "appears in the message line." if written else "")
        if ctx.over_air is not None:
            from app.workflow.gateway import over_air_summary

            text, failed = over_air_summary(ctx.over_air)
            colour = "#b71c1c" if failed else "#1b5e20"
            devices += f"<br><span style='color:{colour}'>{html.escape(text)}</span>"
        self.report.setText(f"<b>Written to {html.escape(str(self.folder_path))}:</b><ul>{items}</ul>"
                            f"Commissioning result and device calibrations saved in "
                            f"{html.escape(str(ctx.store.path))}.{devices}")
        if ctx.progress is not None:
            ctx.progress.finish()
        self.tick()

    def refresh(self) -> None:
        self.runner.pump()
        self.busy = self.runner.pending or bool(self.extras_run) or self.ctx.over_air_pending

    def _write_devices(self) -> list[str]:
        """Send every measured device its calibration record (queued to its link worker)."""
        ctx = self.ctx
        cfg = ctx.radio_config
        sent = []
        for c in ctx.session.calibrations.values():
            if c.source == "measured" and cfg is not None and ctx.hub.on_port(c.id):
                ctx.hub.write_calibration(c.id, dc.device_record(c, cfg.channel, cfg.prf_mhz,
                                                                 ctx.bias_shape()))
                sent.append(c.id)
        return sent

    def autopilot(self) -> None:
        if not self.ctx.session.exported and not self.runner.pending and not self.extras_run:
            self.export()
