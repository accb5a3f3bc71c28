"""Start the wizard: the QApplication, the style sheet, and the autopilot.

The autopilot walks every page with simulated inputs: on each page it starts the simulated
technician (``page.autopilot()``), waits until the flow says the step is complete, saves a
picture of the window, and presses Next; on the last page it exports into the screenshots
folder and finishes.
"""

from __future__ import annotations

import logging
import os
import sys
import time
from pathlib import Path

from PySide6.QtCore import QObject, QTimer
from PySide6.QtWidgets import QApplication

from app.core.site.flow import PageId
from app.gui.turns import painting_everything
from app.resources import RESOURCES

log = logging.getLogger(__name__)

#: A page that is not complete after this long stops the autopilot [s].
PAGE_TIMEOUT_S = 240.0
STYLE = RESOURCES / "style.qss"


class Autopilot(QObject):
    """Drives a CommissioningWizard through every page (see module docstring)."""

    def __init__(self, wizard, shots: Path | None, page_timeout_s: float = PAGE_TIMEOUT_S,
                 window: tuple[int, int] = (1280, 820)) -> None:
        super().__init__(wizard)
        self.window = window
        self.wizard = wizard
        self.shots = shots
        self.page_timeout_s = page_timeout_s
        self.saved: list[Path] = []
        self.error = ""
        self.finished = False
        self.timer = QTimer(self)
        self.timer.setInterval(200)
        self.timer.timeout.connect(self._poll)
        self._page = None
        from app.gui.watchdog import StallWatch

        self.watch = StallWatch(self, where=lambda: PageId(self.wizard.currentId()).name.lower()
                                if self.wizard.currentId() >= 0 else "")

    def start(self) -> None:
        self.wizard.resize(*self.window)  # the same pictures on every machine
        self.wizard.ask_before_closing = False
        self.wizard.ctx.status_message.connect(
            lambda text: print(f"uwbc wizard: {text}", file=sys.stderr, flush=True))
        if self.shots is not None:
            self.wizard.ctx.export_dir = self.shots
            self.wizard.page_of(PageId.EXPORT).folder.setText(str(self.shots))
        QTimer.singleShot(300, self._enter)

    def _enter(self) -> None:
        if not self.watch.timer.isActive() and not self.finished:
            # from the first page on: the window's construction and first appearance (style,
            # layout of every page) come before and are not the pages' work
            self.watch.start()
        self._page = self.wizard.currentPage()
        pid = PageId(self.wizard.currentId())
        print(f"uwbc wizard: autopilot on page {int(pid)} {pid.name.lower()}", file=sys.stderr,
              flush=True)
        self._t0 = time.monotonic()
        self._page.autopilot()
        self.timer.start()

    def _ready(self, page) -> bool:
        return page.isComplete() and getattr(page, "settled", True)

    def _poll(self) -> None:
        page = self.wizard.currentPage()
        if page is None:
            return
        if self._ready(page):
            self.timer.stop()
            # one more refresh so the picture shows the final state
            QTimer.singleShot(400, self._shoot_and_next)
        elif time.monotonic() - self._t0 > self.page_timeout_s:
            self.timer.stop()
            v = page.verdict_now()
            self.error = (f"autopilot: page '{page.title()}' not complete after "
                          f"{self.page_timeout_s:g} s: " + "; ".join(v.blockers or ("still busy",)))
            self._shoot(page)
            self.wizard.reject()

    def _shoot(self, page) -> None:
        if self.shots is None:
            return
        pid = PageId(self.wizard.currentId())
        path = self.shots / f"{int(pid):02d}-{pid.name.lower()}.png"
        with painting_everything():
            self.wizard.grab().save(str(path))
        self.saved.append(path)

    def _shoot_and_next(self) -> None:
        page = self.wizard.currentPage()
        page.tick()
        self._shoot(page)
        if self.wizard.nextId() == -1:
            self.watch.stop()  # closing (threads, the simulator) is not the GUI at work
            self.finished = True
            self.wizard.accept()
            return
        self.wizard.next()
        QTimer.singleShot(300, self._enter)


def make_app() -> QApplication:
    app = QApplication.instance() or QApplication(sys.argv[:1])
    app.setApplicationName("uwbc")
    if STYLE.exists():
        app.setStyleSheet(STYLE.read_text(encoding="utf-8"))
    return app


def build_wizard(site: str | None, db: str | None, speed: float = 1.0, stop_seconds: float = 3.0):
    """The wizard over a simulated site (``site``) or real ports, with its database."""
    from app.gui.context import Commissioning
    from app.gui.wizard import CommissioningWizard
    from app.store import CalibrationStore, default_db_path

    store = CalibrationStore(Path(db) if db else default_db_path())
    try:
        ctx = Commissioning(site, store, speed=speed, stop_seconds=stop_seconds)
    except Exception:
        store.close()
        raise
    return CommissioningWizard(ctx)


def run_wizard(site: str | None, db: str | None, autopilot: bool = False,
               screenshots: str | None = None, speed: float = 1.0, stop_seconds: float = 3.0,
               window: tuple[int, int] = (1280, 820)) -> int:
    """Show the wizard; with ``autopilot`` walk every page (PNG per page in ``screenshots``).

    Returns 0, or 1 when the autopilot could not complete a page.
    """
    app = make_app()
    shots = Path(screenshots) if screenshots else None
    if shots is not None:
        shots.mkdir(parents=True, exist_ok=True)
    wizard = build_wizard(site, db, speed, stop_seconds)
    pilot = None
    if autopilot:
        pilot = Autopilot(wizard, shots, window=window)
        pilot.start()
    wizard.finished.connect(lambda _: app.quit())
    wizard.show()
    if os.environ.get("UWBC_QUIT_AFTER_FIRST_PAGE"):
        # Start-up measurement (make bench, make dist-test): quit once the first page is painted.
        QTimer.singleShot(0, app.quit)
    app.exec()
    wizard.shutdown()
    if pilot is not None:
        if pilot.error:
            print(pilot.error, file=sys.stderr)
            return 1
        if shots is not None:
            print(f"uwbc wizard: {len(pilot.saved)} page pictures and the exports in {shots}",
                  file=sys.stderr)
        print(f"uwbc wizard: {pilot.watch.summary()}", file=sys.stderr)
    return 0
