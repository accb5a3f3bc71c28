"""First page: what the commissioning does, on which site, with which database."""

from __future__ import annotations

import html

from PySide6.QtCore import Qt
from PySide6.QtWidgets import QButtonGroup, QLabel, QRadioButton

from app.core.site.flow import PageId
from app.gui.widgets import FlowPage

STEPS = (
    ("Connect", "plug the anchors (and the tag) in over USB; the wizard checks identities, "
     "firmware and that every device uses the same UWB configuration."),
    ("Device calibration", "pairs of devices at a laser-measured distance give each device's "
     "hardware delay; clock offsets come from the ranging itself. Devices calibrated before "
     "(in the database) skip this."),
    ("Topology discovery", "the anchors range to each other and to the tag carried to "
     "several stops; least squares finds every position and rejects NLOS ranges."),
    ("Surveyed anchors", "type the positions of four anchors you measured (more, or heights "
     "only, help); they fix the site in your coordinates."),
    ("Localization uncertainty", "a live map of how accurately a tag will be located, with "
     "the anchors' uncertainty ellipses: add anchors or tag stops where it is bright."),
    ("Export", "anchor coordinates (CSV, JSON, LPS YAML), the map, the result, and everything "
     "saved in the calibration database."),
)


class WelcomePage(FlowPage):
    """Introduces the steps and says which site and database are used."""

    page_id = PageId.WELCOME
    ok_text = "Press Next to connect the devices."

    def __init__(self, ctx, parent=None) -> None:
        super().__init__(ctx, parent)
        site = ctx.site
        if site is not None:
            usb = sum(1 for d in site.devices if d.usb)
            where = (f"<b>Simulated site:</b> {html.escape(site.name)} ({len(site.devices)} devices, "
                     f"{usb} on USB, {len(site.tag_path)} tag stops). The simulator's control "
                     "channel does the technician's part (placing pairs, the laser meter, "
                     "carrying the tag); everything else runs over the real serial stack.")
        else:
            where = ("<b>Real devices:</b> plug the anchors in over USB (DWM1001-DEV, MDEK1001, "
                     "EVB1000, TREK1000 are recognised) or type their port paths.")
        self.setSubTitle("Commission a UWB site in six steps.")
        intro = QLabel(where)
        intro.setWordWrap(True)
        intro.setTextFormat(Qt.TextFormat.RichText)
        self.body.addWidget(intro)
        items = "".join(f"<li><b>{html.escape(t)}</b>: {html.escape(d)}</li>" for t, d in STEPS)
        steps = QLabel(f"<ol style='margin-left:0px'>{items}</ol>")
        steps.setWordWrap(True)
        steps.setTextFormat(Qt.TextFormat.RichText)
        steps.setObjectName("steps")
        self.body.addWidget(steps)
        db = QLabel(f"Calibration database: {html.escape(str(ctx.store.path))}. The same steps "
                    "without a window: uwbc commission (docs/commissioning.md).")
        db.setObjectName("small")
        db.setWordWrap(True)
        self.body.addWidget(db)
        self.resume_button = QRadioButton("")
        self.new_button = QRadioButton("New site (start from the first step)")
        group = QButtonGroup(self)
        group.addButton(self.resume_button)
        group.addButton(self.new_button)
        self.body.addWidget(self.resume_button)
        self.body.addWidget(self.new_button)
        self.runs = ctx.open_runs()
        if self.runs:
            run = self.runs[0]
            step = PageId(run.step).name.lower().replace("_", " ") if run.step in PageId._value2member_map_ else "start"
            when = run.updated_at.replace("T", " ")[:16]
            name = run.site or "the real-device site"
            self.resume_button.setText(f"Resume site {name} (step {step} reached, {when} UTC): "
                                       "what was recorded is not recorded again")
            self.resume_button.setChecked(True)
        else:
            self.resume_button.setVisible(False)
            self.new_button.setVisible(False)
            self.new_button.setChecked(True)
        self.revisit = None
        if site is not None:  # the revisit needs the site's devices (simulated here)
            from app.gui.revisit_panel import RevisitPanel

            self.revisit = RevisitPanel(ctx)
            self.body.addWidget(self.revisit)
        self.body.addStretch(1)

    def validatePage(self) -> bool:
        """Next: resume the run offered, or begin a new one."""
        self.ctx.begin_run(resume=bool(self.runs) and self.resume_button.isChecked())
        return True
