"""The wizard's side of a step controller: its requests, its computations, its messages.

A page owns one :class:`StepRunner` over its :class:`app.workflow.steps.Step`. From the
page's timer :meth:`StepRunner.pump` polls the step with the newest exchanges (cheap: the
step counts only new rows), starts the step's :class:`~app.workflow.steps.Task` in the
given background runner (never on the GUI thread), and passes the step's messages to the
status line. What the step asks of the technician is done by a person (the page forwards
the button press or the laser reading to ``step.hands_done``) or, on a simulated site, by
the simulator's hands in the ``hands`` runner: once per press (:meth:`simulate_request`),
or for every request while :attr:`auto` is on.
"""

from __future__ import annotations

import logging
import time

from PySide6.QtCore import QObject, Signal

from app.workflow.steps.driver import SimHands

log = logging.getLogger(__name__)


class StepRunner(QObject):
    """Drives one step controller from the GUI thread (see module docstring)."""

    #: A message of the step: (level, text).
    message = Signal(str, str)
    #: The step's task finished (its name), or the step finished.
    changed = Signal()

    def __init__(self, ctx, step, runner, parent=None) -> None:
        super().__init__(parent)
        self.ctx = ctx
        self.step = step
        self.runner = runner
        self.auto = False
        self.hands_run = 0
        self.task_run = 0
        self._task = None
        self._hands_req = None
        ctx.hands.finished.connect(self._hands_finished)
        ctx.hands.failed.connect(self._hands_failed)
        runner.finished.connect(self._task_finished)
        runner.failed.connect(self._task_failed)

    @property
    def pending(self) -> bool:
        """A request being done by the simulator's hands, or a task running."""
        return bool(self.hands_run or self.task_run)

    def start(self) -> None:
        if not self.step.started:
            self.step.start(time.monotonic())
        self.pump()

    # --- the simulator's hands ---------------------------------------------------------------
    def simulate_request(self) -> bool:
        """Let the simulator's hands do the current request once; False when there is none."""
        req = self.step.request
        if req is None or self.hands_run or self.ctx.sim is None:
            return False
        self._hands_req = req
        self.hands_run = self.ctx.hands.start(SimHands(self.ctx.sim).do, req)
        return True

    def _hands_finished(self, run_id: int, value) -> None:
        if run_id != self.hands_run or run_id == 0:
            return
        self.hands_run = 0
        if self.step.request is self._hands_req:
            self.step.hands_done(time.monotonic(), value)
        self.pump()

    def _hands_failed(self, run_id: int, message: str) -> None:
        if run_id != self.hands_run or run_id == 0:
            return
        self.hands_run = 0
        self.auto = False
        self.message.emit("error", f"simulator: {message}")

    # --- the step's computations -----------------------------------------------------------
    def _task_finished(self, run_id: int, value) -> None:
        if run_id != self.task_run or run_id == 0:
            return
        self.task_run = 0
        if self.step.task is self._task:
            self.step.task_done(time.monotonic(), value)
        self.pump()
        self.changed.emit()

    def _task_failed(self, run_id: int, message: str) -> None:
        if run_id != self.task_run or run_id == 0:
            return
        self.task_run = 0
        if self.step.task is self._task:
            self.step.task_failed(time.monotonic(), message)
        self.pump()
        self.changed.emit()

    # --- the timer -----------------------------------------------------------------------------
    def pump(self) -> None:
        """Poll the step, start what it asks for, pass its messages on (cheap; the timer's)."""
        step = self.step
        self.ctx.show_write_errors()
        if not step.started:
            return
        sim = self.ctx.sim
        for chore in getattr(step, "take_chores", lambda: [])():
            if sim is not None:
                self.ctx.hands.start(SimHands(sim).do, chore)
        if step.task is not None and not self.task_run:
            self._task = step.task
            self.task_run = self.runner.start(step.task.run, progress=True)
        if step.request is not None and self.auto and not self.hands_run:
            self.simulate_request()
        if step.busy:
            step.poll(time.monotonic(), self.ctx.collector.snapshot())
        for m in step.take_messages():
            self.message.emit(m.level, m.text)
            self.ctx.say(m.level, m.text)

    def cancel(self) -> None:
        self.auto = False
        if self.task_run:
            self.runner.cancel()
            self.task_run = 0
        self.step.cancel(time.monotonic())
