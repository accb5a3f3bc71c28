"""Step 6: the anchor coordinates, the map and the result, into files and the database."""

from __future__ import annotations

import html
from pathlib import Path

from PySide6.QtCore import Qt
from PySide6.QtWidgets import (QCheckBox, QFileDialog, QGridLayout, QHBoxLayout, QLabel,
                               QLineEdit, QPushButton)

from app.core.flow import PageId
from app.errors import UwbcError
from app.gui.heatmap_image import render_png
from app.gui.report import export_extras
from app.gui.widgets import FlowPage
from app.workflow import devicecal as dc
from app.workflow import exports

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
        self.export_button = QPushButton("Export")
        self.export_button.clicked.connect(self.export)
        self.body.addWidget(self.export_button, 0, Qt.AlignmentFlag.AlignLeft)
        self.report = QLabel("")
        self.report.setWordWrap(True)
        self.report.setTextFormat(Qt.TextFormat.RichText)
        self.body.addWidget(self.report, 1)

    def _browse(self) -> None:
        path = QFileDialog.getExistingDirectory(self, "Export folder", self.folder.text())
        if path:
            self.folder.setText(path)

    def export(self) -> None:
        ctx = self.ctx
        out = ctx.aligned
        if out is None or out.map is None:
            self.report.setText("<span style='color:#b71c1c'>No aligned result to export yet.</span>")
            return
        folder = Path(self.folder.text()).expanduser()
        which = [k for k, box in self.boxes.items() if box.isChecked()]
        try:
            folder.mkdir(parents=True, exist_ok=True)
            files = exports.write_all(folder, out.result, out.map, data=out.data, renderer=render_png,
                                      pairs=ctx.pairs, delays=ctx.delays,
                                      calibrations=ctx.session.calibrations, which=which,
                                      extra={"acceptance": ctx.session.acceptance.to_dict()}
                                      if ctx.session.acceptance is not None else None)
            files.update(export_extras(ctx, folder, files))  # verification.csv, report.pdf
            if ctx.site is not None:
                exports.save_to_store(ctx.store, ctx.site, out.result, ctx.survey_check,
                                      ctx.session.devices, ctx.session_id)
            else:
                doc = exports.solver.result_document(out.result)
                ctx.store.save_commissioning(ctx.session.site or "site", doc, session=ctx.session_id)
        except (UwbcError, OSError) as exc:
            self.report.setText("<span style='color:#b71c1c'>Export failed: "
                                f"{html.escape(str(exc))}</span>")
            return
        ctx.session.exported = tuple(str(p) for p in files.values())
        written = self._write_devices() if self.to_devices.isChecked() else []
        items = "".join(f"<li>{html.escape(p.name)}</li>" for p in files.values())
        devices = (f"<br>Calibration records sent to {', '.join(written)}." if written else "")
        self.report.setText(f"<b>Written to {html.escape(str(folder))}:</b><ul>{items}</ul>"
                            f"Commissioning result and device calibrations saved in "
                            f"{html.escape(str(ctx.store.path))}.{devices}")
        self.tick()

    def _write_devices(self) -> list[str]:
        """Send every measured device its calibration record (queued to its link worker)."""
        ctx = self.ctx
        cfg = ctx.radio_config
        sent = []
        for c in ctx.session.calibrations.values():
            if c.source == "measured" and cfg is not None:
                ctx.hub.write_calibration(c.id, dc.device_record(c, cfg.channel, cfg.prf_mhz,
                                                                 ctx.bias_shape()))
                sent.append(c.id)
        return sent

    def autopilot(self) -> None:
        if not self.ctx.session.exported:
            self.export()
