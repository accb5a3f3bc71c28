"""Helpers shared by tests: run the real ``uwbc`` command in a subprocess."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

#: ``uwbc commission`` options of the end-to-end runs on the demo site: the device seconds a
#: stop and a pair take are shortened, the accuracy the tests ask for is not.
DEMO_FAST = ("--speed", "1.5", "--stop-seconds", "1.5", "--pair-exchanges", "40")
#: Verification points on the demo hall's floor (id, x, y, z [m]), where the tag is put after
#: the solve (``uwbc commission --verify``).
DEMO_POINTS = [("P1", 2.0, 2.0, 1.0), ("P2", 10.0, 7.5, 1.2), ("P3", 18.0, 2.0, 1.0),
               ("P4", 18.5, 13.0, 1.1), ("P5", 2.0, 13.0, 1.0), ("P6", 10.0, 1.5, 1.3),
               ("P7", 15.0, 8.0, 0.8), ("P8", 5.0, 10.0, 1.5), ("P9", 18.5, 1.2, 1.0),
               ("P10", 12.0, 12.0, 1.2)]


def run_uwbc(*args: str, timeout: float = 300, **kw) -> subprocess.CompletedProcess:
    """``python -m app ARGS`` with this checkout first on the path; text output captured."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), **kw.pop("env", {})}
    return subprocess.run([sys.executable, "-m", "app", *map(str, args)], capture_output=True,
                          text=True, timeout=timeout, env=env, **kw)


def call_uwbc(*args: object) -> tuple[int, str, str]:
    """``uwbc ARGS`` in this process (no interpreter start): (exit code, stdout, stderr).

    An exception the command does not turn into an exit code propagates (a traceback is a
    test failure).
    """
    import contextlib
    import io

    from app.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main([str(a) for a in args])
        except SystemExit as exc:  # argparse
            rc = int(exc.code or 0)
    return rc, out.getvalue(), err.getvalue()


def one_line_error(err: str) -> bool:
    """True when ``err`` is exactly one non-empty line (the promised form of an exit-2 message)."""
    text = err.strip("\n")
    return bool(text) and "\n" not in text and "\r" not in text and "Traceback" not in text


def copy_db(src: Path, dst: Path) -> Path:
    """A consistent copy of the SQLite database ``src`` at ``dst`` (the backup API)."""
    import sqlite3

    with sqlite3.connect(src) as a, sqlite3.connect(dst) as b:
        a.backup(b)
    a.close()
    b.close()
    return dst


def write_points(path: Path, points=DEMO_POINTS) -> Path:
    """A verification points CSV (id,x,y,z) at ``path``."""
    import csv

    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["id", "x", "y", "z"])
        w.writerows(points)
    return path
