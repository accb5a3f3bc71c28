"""Step 4: geometric alignment (paper Section III-C): the surveyed anchors, typed or loaded.

One row per anchor: x, y, z in metres and optionally the survey's standard deviation. Empty
cells are "not measured"; a row with only z is a height-only survey. Every cell is checked
as it is typed (numbers, metres, possible coordinates, known and unique ids); a wrong cell
turns red and says why. Four anchors with x, y and z are needed; nearly coplanar surveys
are warned about (a mirrored site then fits almost as well).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PySide6.QtGui import QColor
from PySide6.QtWidgets import (QFileDialog, QHBoxLayout, QHeaderView, QLabel, QPushButton,
                               QTableWidget, QTableWidgetItem)

from app.core.site.flow import PageId, SurveyStatus
from app.errors import InputError
from app.gui.widgets import FlowPage
from app.workflow.survey import COLUMNS, check_table, read_table

BAD = QColor("#ffcdd2")


def autopilot_survey(site, site_path: Path | None) -> list[list[str]]:
    """The simulated technician's survey: the site's own survey file when it has one
    (``NAME_survey.csv`` beside ``NAME.json``), else four anchors spanning the site measured
    to the millimetre and the heights of the others."""
    if site_path is not None:
        beside = site_path.with_name(f"{site_path.stem}_survey.csv")
        if beside.exists():
            return read_table(beside)[0]
    anchors = [d for d in site.devices if d.role == "anchor"]
    xy = np.array([d.position_m[:2] for d in anchors])
    corners = []
    for direction in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
        k = int(np.argmax(xy @ np.array(direction, dtype=float)))
        if k not in corners:
            corners.append(k)
    rows = []
    for k, d in enumerate(anchors):
        x, y, z = d.position_m
        if k in corners:
            rows.append([d.id, f"{x:.3f}", f"{y:.3f}", f"{z:.3f}", "0.01"])
        else:
            rows.append([d.id, "", "", f"{z:.3f}", "0.02"])
    return rows


class SurveyPage(FlowPage):
    """The survey table with cell-by-cell checks."""

    page_id = PageId.SURVEY
    ok_text = "Survey usable: press Next to align the topology and see the uncertainty."

    def __init__(self, ctx, parent=None) -> None:
        super().__init__(ctx, parent)
        self.setSubTitle("Type the positions you measured (metres, in your site's coordinates). "
                         "Four anchors with x, y and z are enough; heights of the others help.")
        self.table = QTableWidget(0, len(COLUMNS))
        self.table.setHorizontalHeaderLabels(("anchor id", "x [m]", "y [m]", "z [m]",
                                              "std [m] (optional)"))
        self.table.horizontalHeader().setSectionResizeMode(QHeaderView.ResizeMode.Stretch)
        self.table.verticalHeader().setVisible(True)
        self.table.itemChanged.connect(self._changed)
        self.body.addWidget(self.table, 1)
        row = QHBoxLayout()
        load = QPushButton("Load survey CSV ...")
        load.clicked.connect(self._browse)
        row.addWidget(load)
        add = QPushButton("Add row")
        add.clicked.connect(lambda: self.table.setRowCount(self.table.rowCount() + 1))
        row.addWidget(add)
        clear = QPushButton("Clear coordinates")
        clear.clicked.connect(self.clear)
        row.addWidget(clear)
        row.addStretch(1)
        self.summary = QLabel("")
        row.addWidget(self.summary)
        self.body.addLayout(row)
        self._filling = False
        self.check = None

    def initializePage(self) -> None:
        if self.table.rowCount() == 0:
            prog = self.ctx.progress
            stored = prog.state.get("survey_rows") if prog is not None else None
            if stored and {r[0] for r in stored} == set(self.ctx.anchors):
                self.fill([list(map(str, r)) for r in stored])  # typed before this run resumed
            else:
                self.fill([[a, "", "", "", ""] for a in self.ctx.anchors])
        super().initializePage()

    def validatePage(self) -> bool:
        """Next: the survey as typed is kept for a resumed run."""
        if self.ctx.progress is not None:
            self.ctx.progress.remember(survey_rows=self.rows())
        return True

    def rows(self) -> list[list[str]]:
        out = []
        for r in range(self.table.rowCount()):
            out.append([(self.table.item(r, c).text() if self.table.item(r, c) else "")
                        for c in range(len(COLUMNS))])
        return out

    def fill(self, rows) -> None:
        """Put rows of text into the table (replacing it) and check them."""
        self._filling = True
        self.table.setRowCount(len(rows))
        for r, row in enumerate(rows):
            for c in range(len(COLUMNS)):
                text = row[c] if c < len(row) else ""
                self.table.setItem(r, c, QTableWidgetItem(text))
        self._filling = False
        self.validate()

    def set_cell(self, row: int, column: int, text: str) -> None:
        """Type into one cell (as the technician would)."""
        item = self.table.item(row, column)
        if item is None:
            self.table.setItem(row, column, QTableWidgetItem(text))
        else:
            item.setText(text)

    def clear(self) -> None:
        self.fill([[r[0], "", "", "", ""] for r in self.rows()])

    def _browse(self) -> None:
        path, _ = QFileDialog.getOpenFileName(self, "Survey CSV", "", "CSV files (*.csv)")
        if path:
            self.load(path)

    def load(self, path) -> None:
        try:
            rows, _ = read_table(path)
        except InputError as exc:
            self.ctx.session.survey = SurveyStatus(errors=(str(exc),))
            self.tick()
            return
        self.fill(rows)

    def _changed(self, item) -> None:
        if not self._filling:
            self.validate()

    def validate(self) -> None:
        check = check_table(self.rows(), self.ctx.anchors)
        self.check = check
        self.ctx.survey_check = check
        self.ctx.session.survey = check.status
        bad = {(p.row, COLUMNS.index(p.column)): p.message for p in check.problems}
        self._filling = True
        for r in range(self.table.rowCount()):
            for c in range(len(COLUMNS)):
                item = self.table.item(r, c)
                if item is None:
                    item = QTableWidgetItem("")
                    self.table.setItem(r, c, item)
                msg = bad.get((r, c))
                item.setBackground(BAD if msg else QColor("white"))
                item.setToolTip(msg or "")
        self._filling = False
        st = check.status
        self.summary.setText(f"{len(st.full)} anchors with x, y, z; {len(st.height_only)} with "
                             "height only")
        self.tick()

    def problem_cells(self) -> set[tuple[int, int]]:
        """(row, column) of every cell marked wrong."""
        if self.check is None:
            return set()
        return {(p.row, COLUMNS.index(p.column)) for p in self.check.problems}

    def autopilot(self) -> None:
        if self.ctx.site is not None and not (self.check and self.check.survey is not None
                                              and len(self.check.status.full) >= 4):
            self.fill(autopilot_survey(self.ctx.site, self.ctx.site_path))
