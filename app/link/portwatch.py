"""Ports coming and going while the connect step is open (hot-plug), without Qt.

``PortWatcher.poll()`` scans (``app.link.discovery.scan_ports``), and says which ports
appeared and vanished since the last poll and which are due to be tried (again): a new port
at once, a port that failed once again when it reappears (replugged) or ``retry_s`` later.
The wizard's connect page polls it from a timer; a Rescan button polls at once.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

from app.errors import InputError
from app.link.discovery import Candidate, scan_ports

#: A port that failed is tried again this long after the failure [s] (or when replugged).
RETRY_S = 3.0


@dataclass(frozen=True)
class PortChanges:
    """What one poll found: ports appeared, vanished, and to be tried now (paths)."""

    added: tuple[str, ...] = ()
    removed: tuple[str, ...] = ()
    due: tuple[str, ...] = ()
    problem: str = ""


@dataclass
class PortWatcher:
    """Watches the USB ports with a known UWB id. ``scan`` returns Candidates."""

    scan: Callable[[], list[Candidate]] = scan_ports
    retry_s: float = RETRY_S
    clock: Callable[[], float] = time.monotonic
    present: dict[str, Candidate] = field(default_factory=dict)
    failed_at: dict[str, float] = field(default_factory=dict)
    working: set[str] = field(default_factory=set)

    def poll(self) -> PortChanges:
        try:
            found = {c.path: c for c in self.scan()}
        except InputError as exc:
            return PortChanges(problem=str(exc))
        now = self.clock()
        added = tuple(p for p in found if p not in self.present)
        removed = tuple(p for p in self.present if p not in found)
        self.present = found
        for p in removed:
            self.working.discard(p)
            if p in self.failed_at:
                self.failed_at[p] = -float("inf")  # try at once when it comes back
        due = [p for p in added if p not in self.working and p not in self.failed_at]
        for p, t in list(self.failed_at.items()):
            if p in found and now - t >= self.retry_s:
                due.append(p)
                del self.failed_at[p]
        return PortChanges(added, removed, tuple(dict.fromkeys(due)))

    def mark_failed(self, path: str) -> None:
        """The port was tried and did not answer: try it again later or when replugged."""
        self.working.discard(path)
        self.failed_at[path] = self.clock()

    def mark_working(self, path: str) -> None:
        self.working.add(path)
        self.failed_at.pop(path, None)

    @property
    def paths(self) -> list[str]:
        return list(self.present)
