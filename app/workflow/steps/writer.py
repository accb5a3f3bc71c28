"""Database writes off the caller's thread, in order (the wizard's GUI thread never waits).

The steps write their progress and calibrations through ``StepContext.defer``. Headless it
runs the write at once; the wizard gives a :class:`DeferredWriter`: one worker thread that
runs the writes in the order they were asked for. An error is kept in :attr:`errors` for
the GUI to show; :meth:`close` waits until every write is done.
"""

from __future__ import annotations

import logging
from collections import deque
from concurrent.futures import ThreadPoolExecutor

log = logging.getLogger(__name__)


def run_now(fn, *args, **kwargs):
    """The headless ``defer``: run the write now."""
    return fn(*args, **kwargs)


class DeferredWriter:
    """Runs ``fn(*args, **kwargs)`` calls one after another on a worker thread."""

    def __init__(self, name: str = "database") -> None:
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix=name)
        self.errors: deque[str] = deque(maxlen=50)
        self.closed = False

    def __call__(self, fn, *args, **kwargs) -> None:
        if self.closed:
            run_now(fn, *args, **kwargs)
            return
        fut = self._pool.submit(fn, *args, **kwargs)
        fut.add_done_callback(self._done)

    def _done(self, fut) -> None:
        exc = fut.exception()
        if exc is not None:
            log.error("a database write failed: %s", exc)
            self.errors.append(str(exc))

    def take_errors(self) -> list[str]:
        out = list(self.errors)
        self.errors.clear()
        return out

    def close(self) -> None:
        """Wait for every write asked for, then stop the thread."""
        if not self.closed:
            self.closed = True
            self._pool.shutdown(wait=True)
