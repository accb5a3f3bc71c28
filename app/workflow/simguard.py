"""Runs the simulator as a child that ends with its parent, even after ``kill -9``.

``python -m app.workflow.simguard CMD...`` starts CMD and waits for it. Its standard input is
a pipe whose other end only the parent (the wizard or ``uwbc commission``) holds: when the
parent ends in any way, the pipe reaches end of file and the guard stops CMD (SIGTERM, then
SIGKILL). A SIGTERM to the guard is passed on to CMD. The exit code is CMD's.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import threading

#: Seconds CMD gets to end after SIGTERM before SIGKILL.
GRACE_S = 5.0


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(GRACE_S)
        except subprocess.TimeoutExpired:
            proc.kill()


def main(cmd: list[str]) -> int:
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL)

    def watch_parent() -> None:
        try:
            while sys.stdin.buffer.read(1024):
                pass
        except OSError:
            pass
        _stop(proc)

    signal.signal(signal.SIGTERM, lambda *_: _stop(proc))
    signal.signal(signal.SIGINT, lambda *_: _stop(proc))
    threading.Thread(target=watch_parent, name="parent-watch", daemon=True).start()
    return proc.wait()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
