"""Start ``uwbc commission --simulate`` and kill it with SIGKILL at a given progress."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

from app.resources import DEMO_SITE, DEMO_SURVEY
from tests.helpers import ROOT

FAST = ("--speed", "1.5", "--stop-seconds", "1.5", "--pair-exchanges", "40")
_PCT = re.compile(r"\]\s+(\d+) %")


def command(out: Path, db: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "app", "commission", "--simulate", str(DEMO_SITE), "--survey",
            str(DEMO_SURVEY), "-o", str(out), "--db", str(db), *FAST, *extra]


def env() -> dict:
    return {**os.environ, "PYTHONPATH": str(ROOT)}


def run_killed_at(out: Path, db: Path, percent: float, timeout_s: float = 240) -> tuple[str, float]:
    """Run until the progress reaches ``percent``, then SIGKILL; (stderr so far, seconds run)."""
    t0 = time.monotonic()
    proc = subprocess.Popen(command(out, db), stderr=subprocess.PIPE, stdout=subprocess.DEVNULL,
                            text=True, env=env())
    lines = []
    try:
        for line in proc.stderr:
            lines.append(line)
            m = _PCT.search(line)
            if m and int(m.group(1)) >= percent:
                proc.send_signal(signal.SIGKILL)
                break
            if time.monotonic() - t0 > timeout_s:
                raise TimeoutError(f"no {percent} % within {timeout_s} s")
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
        proc.wait(30)
        proc.stderr.close()
    return "".join(lines), time.monotonic() - t0


def run_to_end(out: Path, db: Path, *extra: str, timeout_s: float = 300):
    """Run to the end; (CompletedProcess, seconds)."""
    t0 = time.monotonic()
    proc = subprocess.run(command(out, db, *extra), capture_output=True, text=True,
                          timeout=timeout_s, env=env())
    return proc, time.monotonic() - t0


def recorded(log: str) -> tuple[set[str], set[str]]:
    """(pairs, tag stops) a run recorded itself, from its progress lines."""
    pairs = set(re.findall(r"\s([A-Z]\w*-[A-Z]\w*): laser ", log))
    stops = set(re.findall(r"\s(\w+@\d+) recorded", log))
    return pairs, stops


def stored(db: Path, kind: str) -> tuple[set[str], set[str]]:
    """(pairs, tag stops) the database holds for the unfinished run of ``kind``."""
    from app.store import CalibrationStore

    with CalibrationStore(db) as store:
        runs = store.open_runs(kind)
        if not runs:
            return set(), set()
        return ({it.name for it in store.items(runs[0].id, "pair")},
                {it.name for it in store.items(runs[0].id, "stop")})
