"""Driving step controllers without a GUI: the loop ``uwbc commission`` runs.

:func:`drive` runs one step to its end on the caller's thread: it pumps the station (journal
and collector), polls the step with the newest exchanges, does what the step asks of the
technician through :class:`SimHands` (the simulator's control channel) and runs the step's
computations directly. The wizard does the same with its timer, its link workers and its
background runner (app.gui.widgets.StepDriver).
"""

from __future__ import annotations

import logging
import time
from typing import Callable

from app.errors import CalibrationError, LinkError
from app.workflow.steps.base import HandsRequest, Step

log = logging.getLogger(__name__)


class SimHands:
    """The simulator's hands: placing pairs, the laser meter, mounting, carrying the tag."""

    def __init__(self, sim) -> None:
        self.sim = sim

    def do(self, req: HandsRequest):
        """Carry out ``req``; returns the laser reading for ``place_pair``, else None."""
        if req.action == "place_pair":
            a, b, distance = req.args
            self.sim.place_pair(a, b, distance)
            return self.sim.laser(a, b)
        if req.action == "mount":
            self.sim.mount(*req.args)
            return None
        if req.action == "tag_to_stop":
            self.sim.tag_to_stop(*req.args)
            return None
        raise ValueError(f"the simulated technician cannot {req.action}")


def drive(step: Step, station, hands, *, say: Callable[[float, str], None] | None = None,
          span: tuple[float, float] = (0.0, 1.0), should_stop: Callable[[], bool] | None = None,
          clock: Callable[[], float] = time.monotonic, error=LinkError):
    """Run ``step`` to its end; its result. ``say(fraction, text)``: progress lines
    (fraction -1: detail); ``span``: the overall fraction this step covers.

    Raises ``error`` (default LinkError) with the step's message when it fails, and
    KeyboardInterrupt when ``should_stop()`` says so (the step is cancelled first).
    """
    say = say or (lambda f, t: None)
    should_stop = should_stop or (lambda: False)
    lo, hi = span
    last_text = ""

    def flush() -> None:
        nonlocal last_text
        for m in step.take_messages():
            prefix = "warning: " if m.level in ("warning", "question") else ""
            if m.level != "error":
                say(-1, prefix + m.text)
        f, text = step.progress
        head = text.split(":")[0]
        if text and head != last_text:
            last_text = head
            say(lo + (hi - lo) * max(0.0, min(1.0, f)), text)

    if not step.started:
        step.start(clock())
    while True:
        flush()
        if step.failed:
            raise error(step.failed)
        if step.done:
            return step.result
        if should_stop():
            step.cancel(clock())
            raise KeyboardInterrupt
        for chore in getattr(step, "take_chores", lambda: [])():
            hands.do(chore)
        if step.request is not None:
            value = hands.do(step.request)
            step.hands_done(clock(), value)
        elif step.task is not None:
            task = step.task
            try:
                value = task.run(progress=lambda f, t: say(lo + (hi - lo) * f, f"{task.name}: {t}"),
                                 should_stop=should_stop)
            except (CalibrationError, ValueError) as exc:
                step.task_failed(clock(), str(exc))
            else:
                step.task_done(clock(), value)
        else:
            station.pump(0.05)
            step.poll(clock(), station.collector.snapshot())
