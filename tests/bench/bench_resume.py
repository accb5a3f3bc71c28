"""Resuming ``uwbc commission`` after kill -9: the resumed run against a fresh one.

A fresh run on the demo hall is timed; a second run is killed with SIGKILL at 60 % of its
progress and the same command started again; the resumed run's time is printed as a ratio of
the fresh run's, measured in the same session (target: <= 0.6).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

from tests.workflow.resumehelp import run_killed_at, run_to_end

TARGET = 0.6


def main() -> int:
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        proc, fresh_s = run_to_end(tmp / "fresh", tmp / "fresh.db")
        if proc.returncode != 0:
            print(proc.stderr[-2000:])
            return 1
        _, killed_s = run_killed_at(tmp / "resumed", tmp / "resumed.db", 60)
        proc, resumed_s = run_to_end(tmp / "resumed", tmp / "resumed.db")
        if proc.returncode != 0:
            print(proc.stderr[-2000:])
            return 1
    ratio = resumed_s / fresh_s
    print(f"fresh run {fresh_s:.1f} s; killed at 60 % after {killed_s:.1f} s; resumed run "
          f"{resumed_s:.1f} s = {ratio:.2f} x the fresh run (target <= {TARGET})")
    return 0 if ratio <= TARGET else 1


if __name__ == "__main__":
    raise SystemExit(main())
