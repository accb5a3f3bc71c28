"""Pieces every page uses: the flow's verdict in plain words, progress rows, the page base."""

from __future__ import annotations

import html
import math
import time

from PySide6.QtCore import Qt, QTimer, Signal
from PySide6.QtWidgets import (QHBoxLayout, QLabel, QProgressBar, QPushButton, QSizePolicy,
                               QVBoxLayout, QWidget, QWizardPage)

from app.core.site.flow import TITLES, PageId, Verdict

#: Pages re-read the session and their data this often [ms] (not once per message).
REFRESH_MS = 200
#: Notes shown before the list is opened ("show all"); few, so that the plots keep their
#: room at 1000 x 700.
NOTES_SHOWN = 4
#: A progress row's words change at most this often [s] (the bar at every step).
TEXT_EVERY_S = 0.25
#: The message line shows this many of the newest messages.
MESSAGE_LINES = 3


class VerdictPanel(QLabel):
    """What stops the technician from going on (red) and what to look at (amber)."""

    def __init__(self, parent=None) -> None:
        super().__init__(parent)
        self.setObjectName("verdict")
        self.setWordWrap(True)
        self.setTextFormat(Qt.TextFormat.RichText)
        self.setSizePolicy(QSizePolicy.Policy.Preferred, QSizePolicy.Policy.Maximum)
        self.setTextInteractionFlags(Qt.TextInteractionFlag.LinksAccessibleByMouse
                                     | Qt.TextInteractionFlag.LinksAccessibleByKeyboard)
        self.linkActivated.connect(lambda _link: self.toggle_notes())
        self._last = None
        self._verdict: tuple | None = None
        #: Every note shown (the technician opened the list), not only the first few.
        self.expanded = False

    def toggle_notes(self) -> None:
        """Show every note, or only the first few again."""
        self.expanded = not self.expanded
        if self._verdict is not None:
            self.show_verdict(*self._verdict)

    def show_verdict(self, v: Verdict, ok_text: str = "Ready: press Next.") -> None:
        key = (v.ok, v.blockers, v.warnings, v.notes, ok_text, self.expanded)
        if key == self._last:
            return
        self._last = key
        self._verdict = (v, ok_text)
        parts = []
        for b in v.blockers:
            parts.append(f"<div style='color:#b71c1c'>&#10007; {html.escape(b, quote=False)}</div>")
        shown = v.warnings if self.expanded else v.warnings[:NOTES_SHOWN]
        for w in shown:
            parts.append(f"<div style='color:#8d6e00'>&#9888; {html.escape(w, quote=False)}</div>")
        if len(v.warnings) > NOTES_SHOWN:
            link = ("show fewer notes" if self.expanded
                    else f"... and {len(v.warnings) - NOTES_SHOWN} more notes: show all")
            parts.append(f"<div><a href='#notes'>{link}</a></div>")
        for n in v.notes[:3]:
            parts.append(f"<div style='color:#37474f'>&#8505; {html.escape(n, quote=False)}</div>")
        if v.ok:
            text = html.escape(ok_text, quote=False)
            parts.insert(0, f"<div style='color:#1b5e20'><b>&#10003; {text}</b></div>")
        self.setText("".join(parts))


class ProgressRow(QWidget):
    """A progress bar with a count, the elapsed time and a Cancel button."""

    cancelled = Signal()

    def __init__(self, parent=None) -> None:
        super().__init__(parent)
        self.bar = QProgressBar()
        self.bar.setRange(0, 1000)
        self.bar.setTextVisible(False)
        self.text = QLabel("")
        self.text.setWordWrap(True)  # long messages (a pair left out of the fit) stay whole
        self.text.setMinimumWidth(self.text.fontMetrics().horizontalAdvance("x" * 24))
        self.elapsed = QLabel("")
        self.elapsed.setMinimumWidth(self.elapsed.fontMetrics().horizontalAdvance(" 0000.0 s"))
        self.cancel = QPushButton("Cancel")
        self.cancel.clicked.connect(self.cancelled)
        lay = QHBoxLayout(self)
        lay.setContentsMargins(0, 0, 0, 0)
        lay.addWidget(self.bar, 2)
        lay.addWidget(self.text, 3)
        lay.addWidget(self.elapsed)
        lay.addWidget(self.cancel)
        self._t0: float | None = None
        self._shown_at = -math.inf
        self.idle()

    def begin(self, text: str = "") -> None:
        self._t0 = time.monotonic()
        self._shown_at = -math.inf
        self.cancel.setEnabled(True)
        self.set(0.0, text)

    def set(self, fraction: float, text: str = "") -> None:
        """The bar at ``fraction``; ``text`` and the elapsed time shown at most every
        TEXT_EVERY_S (a new text can re-lay the page out: not at every step of a solve)."""
        self.bar.setValue(int(max(0.0, min(1.0, fraction)) * 1000))
        now = time.monotonic()
        if now - self._shown_at < TEXT_EVERY_S:
            return
        self._shown_at = now
        if text and text != self.text.text():
            self.text.setText(text)
        if self._t0 is not None:
            self.elapsed.setText(f"{now - self._t0:5.1f} s")

    def idle(self, text: str = "") -> None:
        """Nothing running: ``text`` says how the last run ended (the clock stops showing)."""
        self._t0 = None
        self.cancel.setEnabled(False)
        self.text.setText(text)
        self.elapsed.setText("")

    @property
    def running(self) -> bool:
        return self._t0 is not None


class FlowPage(QWizardPage):
    """A wizard page whose completeness is the flow's rule for its step.

    Subclasses fill ``self.body`` (a QVBoxLayout), implement ``refresh()`` (re-read data,
    cheap) and ``autopilot()`` (start the simulated technician's inputs), and may report
    ``busy`` while their own work runs.
    """

    page_id: PageId = PageId.WELCOME
    ok_text = "Ready: press Next."

    def __init__(self, ctx, parent=None) -> None:
        super().__init__(parent)
        self.ctx = ctx
        self.setTitle(TITLES[self.page_id])
        outer = QVBoxLayout(self)
        self.banner = QLabel("")
        self.banner.setObjectName("banner")
        self.banner.setWordWrap(True)
        self.banner.setVisible(False)
        outer.addWidget(self.banner)
        self.body = QVBoxLayout()
        outer.addLayout(self.body, 1)
        self.message_line = QLabel("")
        self.message_line.setObjectName("messages")
        self.message_line.setWordWrap(True)
        self.message_line.setTextFormat(Qt.TextFormat.RichText)
        self.message_line.setVisible(False)
        outer.addWidget(self.message_line)
        self.verdict = VerdictPanel()
        outer.addWidget(self.verdict)
        self._recent: list[tuple[str, str]] = []
        ctx.status_message.connect(self._status)
        self.busy = False
        self._complete = False
        self.timer = QTimer(self)
        self.timer.setInterval(REFRESH_MS)
        self.timer.timeout.connect(self.tick)

    def initializePage(self) -> None:
        self.timer.start()
        self.tick()

    def cleanupPage(self) -> None:
        self.timer.stop()

    def _status(self, text: str) -> None:
        """A message of the commissioning (a step, a link, a device command): the newest 3."""
        level = "error" if text.startswith("Problem: ") else (
            "warning" if text.startswith(("Note: ", "Check: ")) else "info")
        self._recent = (self._recent + [(level, text)])[-MESSAGE_LINES:]
        colours = {"error": "#b71c1c", "warning": "#8d6e00", "info": "#37474f"}
        self.message_line.setText("".join(
            f"<div style='color:{colours[lv]}'>{html.escape(t, quote=False)}</div>"
            for lv, t in self._recent))
        self.message_line.setVisible(True)

    def verdict_now(self) -> Verdict:
        return self.ctx.flow.check(self.page_id, self.ctx.session)

    def _show_links(self) -> None:
        lost = [d.id for d in self.ctx.session.devices if d.usb and not d.connected]
        if lost:
            text = (f"Link lost to {', '.join(lost)}: check the USB cable. Nothing recorded is "
                    "lost, and the wizard carries on when the link is back.")
            relays = [d for d in lost if d in self.ctx.gateways()] if self.ctx.radio_only else []
            if relays and len(relays) == len(self.ctx.gateways()):
                text += (f" {', '.join(relays)} is the gateway: until it is back nothing is "
                         f"heard from the {len(self.ctx.radio_only)} radio-only devices.")
        else:
            text = ""
        if text != self.banner.text():
            self.banner.setText(text)
            self.banner.setVisible(bool(text))

    def tick(self) -> None:
        self._show_links()
        self.refresh()
        v = self.verdict_now()
        self.verdict.show_verdict(v, self.ok_text)
        complete = v.ok and not self.busy
        if complete != self._complete:
            self._complete = complete
            self.completeChanged.emit()

    def isComplete(self) -> bool:
        return self._complete

    def refresh(self) -> None:
        pass

    def autopilot(self) -> None:
        pass

    def stop(self) -> None:
        self.timer.stop()
