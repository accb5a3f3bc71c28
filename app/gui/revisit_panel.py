"""The wizard's start option "revisit a commissioned site" (app.workflow.revisit).

Months after the commissioning: the anchors range to each other again, anchors that moved
are named with the size of the move and located again, the others held, and the updated
result (same world frame, ``"moved": [ids]``) is written into a folder. It runs in the
background on the context's fit runner (stopped with the wizard) with its own connection
to the calibration database.
"""

from __future__ import annotations

import html
from pathlib import Path

from PySide6.QtCore import Qt
from PySide6.QtWidgets import (QFileDialog, QGroupBox, QHBoxLayout, QLabel, QLineEdit,
                               QPushButton, QVBoxLayout)

from app.gui.widgets import ProgressRow


def revisit_task(site_path, result_path, out_dir, db_path, speed, *, progress=None,
                 should_stop=None):
    """The revisit off the GUI thread (its own database connection)."""
    from app.store import CalibrationStore
    from app.workflow.revisit import check

    store = CalibrationStore(Path(db_path))
    try:
        return check(site_path, result_path, out_dir, store, speed=speed, progress=progress,
                     should_stop=should_stop)
    finally:
        store.close()


class RevisitPanel(QGroupBox):
    """Result file, output folder, the check, and which anchors moved."""

    def __init__(self, ctx, parent=None) -> None:
        super().__init__("Or revisit a commissioned site: have anchors moved?", parent)
        self.ctx = ctx
        lay = QVBoxLayout(self)
        row = QHBoxLayout()
        row.addWidget(QLabel("Result:"))
        self.result = QLineEdit("")
        self.result.setPlaceholderText("result.json of the commissioning")
        row.addWidget(self.result, 1)
        browse = QPushButton("Browse ...")
        browse.clicked.connect(self._browse)
        row.addWidget(browse)
        self.check_button = QPushButton("Check the site")
        self.check_button.clicked.connect(lambda: self.start())
        row.addWidget(self.check_button)
        lay.addLayout(row)
        self.progress = ProgressRow()
        self.progress.cancelled.connect(ctx.fitter.cancel)
        lay.addWidget(self.progress)
        self.report = QLabel("")
        self.report.setWordWrap(True)
        self.report.setTextFormat(Qt.TextFormat.RichText)
        lay.addWidget(self.report)
        self.run = 0
        self.outcome = None
        ctx.fitter.finished.connect(self._done)
        ctx.fitter.failed.connect(self._failed)
        ctx.fitter.progressed.connect(self._progress)

    def _browse(self) -> None:
        path, _ = QFileDialog.getOpenFileName(self, "Commissioning result", "", "JSON (*.json)")
        if path:
            self.result.setText(path)

    def start(self, result_path: str | None = None, out_dir: str | None = None) -> None:
        """Run the revisit; the updated result goes to ``out_dir`` (default: beside the
        stored one, in ``revisit/``)."""
        ctx = self.ctx
        path = Path(result_path or self.result.text()).expanduser()
        if not path.is_file() or ctx.site_path is None:
            self.report.setText("<span style='color:#b71c1c'>Choose the commissioning's "
                                "result.json (and start the wizard on the site).</span>")
            return
        out = Path(out_dir) if out_dir else path.parent / "revisit"
        self.outcome = None
        self.check_button.setEnabled(False)
        self.progress.begin("revisit")
        self.run = ctx.fitter.start(revisit_task, str(ctx.site_path), str(path), str(out),
                                    str(ctx.store.path), ctx.speed, progress=True)

    def _progress(self, run_id: int, f: float, text: str) -> None:
        if run_id == self.run:
            self.progress.set(f, text)

    def _done(self, run_id: int, rep) -> None:
        if run_id != self.run:
            return
        self.outcome = rep
        self.check_button.setEnabled(True)
        self.progress.idle("revisit done")
        rows = []
        for t in rep.tests:
            what = (f"<b style='color:#b71c1c'>moved by {t.move_m:.3f} m</b>, now at "
                    + ", ".join(f"{v:.3f}" for v in t.position_m) if t.moved else "in place")
            rows.append(f"<li>{html.escape(t.id)}: {what} ({t.links} links, p = {t.p_value:.1e})</li>")
        head = (f"<b style='color:#b71c1c'>Moved: {html.escape(', '.join(rep.moved))}</b>"
                if rep.moved else "<b style='color:#1b5e20'>The site is intact: no anchor moved.</b>")
        self.report.setText(f"{head}<ul>{''.join(rows)}</ul>Updated result: "
                            f"{html.escape(str(rep.files['result']))}")

    def _failed(self, run_id: int, message: str) -> None:
        if run_id == self.run:
            self.check_button.setEnabled(True)
            self.progress.idle("")
            self.report.setText(f"<span style='color:#b71c1c'>{html.escape(message)}</span>")
