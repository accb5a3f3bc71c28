"""A heartbeat on the GUI thread: how long the longest call kept the event loop busy.

:class:`StallWatch` runs a QTimer every ``interval_ms`` on the GUI thread. Between two beats
the event loop ran whatever was queued; the GUI thread's own processor time between beats
(``time.thread_time``) is the cost of those calls, independent of how busy the machine is.
The wall-clock gap is kept too (it also grows when the machine is loaded, or when the GUI
thread waits for another thread). ``uwbc wizard --autopilot`` reports both at the end; the
GUI tests fail when a call costs more than 50 ms.
"""

from __future__ import annotations

import time

from PySide6.QtCore import QObject, QTimer


class StallWatch(QObject):
    """The worst GUI-thread stall seen while running (see module docstring)."""

    def __init__(self, parent=None, interval_ms: int = 10, where=None) -> None:
        super().__init__(parent)
        self.interval_s = interval_ms / 1000.0
        self.where = where or (lambda: "")
        self.worst_cpu_s = 0.0
        self.worst_gap_s = 0.0
        self.worst_cpu_at = ""
        self.worst_gap_at = ""
        self.beats = 0
        #: (processor seconds, where) of every beat over ``report_s``.
        self.slow: list[tuple[float, str]] = []
        self.report_s = 0.05
        self.timer = QTimer(self)
        self.timer.setInterval(interval_ms)
        self.timer.timeout.connect(self._beat)
        self._wall = self._cpu = None

    def start(self) -> None:
        self._wall, self._cpu = time.perf_counter(), time.thread_time()
        self.timer.start()

    def stop(self) -> None:
        self.timer.stop()

    def _beat(self) -> None:
        wall, cpu = time.perf_counter(), time.thread_time()
        gap = wall - self._wall - self.interval_s
        used = cpu - self._cpu
        self._wall, self._cpu = wall, cpu
        self.beats += 1
        if used > self.report_s:
            self.slow.append((used, self.where()))
        if used > self.worst_cpu_s:
            self.worst_cpu_s, self.worst_cpu_at = used, self.where()
        if gap > self.worst_gap_s:
            self.worst_gap_s, self.worst_gap_at = gap, self.where()

    def summary(self) -> str:
        return (f"longest GUI-thread call {1000 * self.worst_cpu_s:.0f} ms of processor time "
                f"({self.worst_cpu_at}); longest event-loop gap {1000 * self.worst_gap_s:.0f} ms "
                f"({self.worst_gap_at}) over {self.beats} beats")
