"""Helpers shared by tests: run the real ``uwbc`` command in a subprocess."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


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
