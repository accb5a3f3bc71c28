"""The commissioning wizard: one page per step of :class:`app.core.site.flow.Flow`.

The window owns a :class:`app.gui.context.Commissioning` (links, simulator, background work,
database). Closing the window, finishing or cancelling stops every timer, thread, port and
the simulator before the window goes.
"""

from __future__ import annotations

import logging

from PySide6.QtCore import QSettings
from PySide6.QtWidgets import QMessageBox, QWizard

from app.core.site.flow import PageId
from app.gui.connect_page import ConnectPage
from app.gui.context import Commissioning
from app.gui.devicecal_page import DeviceCalPage
from app.gui.export_page import ExportPage
from app.gui.survey_page import SurveyPage
from app.gui.topology_page import TopologyPage
from app.gui.uncertainty_page import UncertaintyPage
from app.gui.verify_page import VerifyPage
from app.gui.welcome_page import WelcomePage

log = logging.getLogger(__name__)

PAGES = {
    PageId.WELCOME: WelcomePage, PageId.CONNECT: ConnectPage, PageId.DEVICE_CAL: DeviceCalPage,
    PageId.TOPOLOGY: TopologyPage, PageId.SURVEY: SurveyPage,
    PageId.UNCERTAINTY: UncertaintyPage, PageId.VERIFY: VerifyPage, PageId.EXPORT: ExportPage,
}


class CommissioningWizard(QWizard):
    """Step-by-step commissioning of a UWB site."""

    def __init__(self, ctx: Commissioning, parent=None) -> None:
        super().__init__(parent)
        self.ctx = ctx
        ctx.setParent(self)
        self.setWindowTitle("UWB commissioning" + (f": {ctx.site.name}" if ctx.site else ""))
        self.setWizardStyle(QWizard.WizardStyle.ClassicStyle)
        self.setOption(QWizard.WizardOption.NoBackButtonOnStartPage, True)
        # Going back would undo recorded measurements; each step is redone from its page.
        self.setOption(QWizard.WizardOption.NoCancelButtonOnLastPage, True)
        self.pages = {}
        for pid, cls in PAGES.items():
            page = cls(ctx)
            self.pages[pid] = page
            self.setPage(int(pid), page)
        self.setStartId(int(PageId.WELCOME))
        self.currentIdChanged.connect(self._page_changed)
        # An explicit minimum size: the wizard then stops resizing its window limits at every
        # page change (which some platforms, like the offscreen one, warn about).
        self.setMinimumSize(1000, 700)
        self._closed = False
        #: Ask before closing with unsaved work (off for the autopilot and the tests).
        self.ask_before_closing = True
        self._restore()

    def _page_changed(self, pid: int) -> None:
        """Only the page on screen re-reads its data (its timer runs); the others rest."""
        for k, page in self.pages.items():
            if int(k) != pid:
                page.timer.stop()
            elif not self._closed and not page.timer.isActive():
                page.timer.start()

    def page_of(self, pid: PageId):
        return self.pages[pid]

    def nextId(self) -> int:
        nxt = self.ctx.flow.next_page(PageId(self.currentId()))
        return -1 if nxt is None else int(nxt)

    def _restore(self) -> None:
        geometry = QSettings("uwbc", "wizard").value("geometry")
        if geometry is not None:
            self.restoreGeometry(geometry)
        else:
            self.resize(1280, 820)

    def shutdown(self) -> None:
        """Stop every page timer, view timer, thread, port and the simulator."""
        if self._closed:
            return
        self._closed = True
        QSettings("uwbc", "wizard").setValue("geometry", self.saveGeometry())
        for page in self.pages.values():
            page.stop()
            for view in ("plan", "heatmap", "elevation"):
                v = getattr(page, view, None)
                if v is not None:
                    v.stop()
        self.ctx.shutdown()
        # The plots go before the window, each on its own (from the event loop). Deleted with
        # the rest of the window, a pyqtgraph scene is torn down while the widgets around it
        # are half gone, and its items' Python overrides run on dead objects (a crash).
        import pyqtgraph as pg

        for v in self.findChildren(pg.GraphicsView):
            v.deleteLater()

    def may_close(self) -> bool:
        """True when nothing unsaved would be left behind, or the technician says so."""
        if self._closed or not self.ask_before_closing or not self.ctx.unsaved:
            return True
        answer = QMessageBox.question(
            self, "Close the commissioning?",
            "The result is not exported yet. What was recorded is kept in the calibration "
            "database: start the wizard again and choose Resume to go on from here.\n\n"
            "Close the wizard now?",
            QMessageBox.StandardButton.Close | QMessageBox.StandardButton.Cancel,
            QMessageBox.StandardButton.Cancel)
        return answer == QMessageBox.StandardButton.Close

    def reject(self) -> None:
        """Esc and Cancel: ask first when there is unsaved work."""
        if self.may_close():
            super().reject()

    def done(self, result: int) -> None:
        self.shutdown()
        super().done(result)

    def closeEvent(self, event) -> None:
        if not self.may_close():
            event.ignore()
            return
        self.shutdown()
        super().closeEvent(event)
