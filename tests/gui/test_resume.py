"""The wizard killed with SIGKILL at 20, 50 and 80 % of its autopilot, then started again.

The welcome page offers the interrupted run (the autopilot takes the offer), and the run
goes on from where it stopped: no pair and no tag stop is recorded twice, every one is
recorded once, and the exported anchors are as good as an uninterrupted run's (within
0.10 m of the site's truth horizontally).
"""

from __future__ import annotations

import csv
import math
import signal
import subprocess
import sys
import time

import pytest

from app.core.site.layout import load_site
from app.store import CalibrationStore
from tests.gui.conftest import small_site
from tests.helpers import ROOT
from tests.workflow.resumehelp import recorded, stored

PAIRS = 9   # 6 ranging devices: a triangle, then two partners each
STOPS = 5
#: Where to kill: after this many lines matching the pattern.
KILL_AT = {20: (r": laser ", 3), 50: (r"T1@2 recorded", 1), 80: (r"autopilot on page 5", 1)}


def _wizard(site, db, cwd):
    env = {"PYTHONPATH": str(ROOT), "QT_QPA_PLATFORM": "offscreen", "PATH": "/usr/bin:/bin"}
    return [sys.executable, "-m", "app", "wizard", "--simulate", site, "--autopilot", "--db",
            str(db), "--speed", "2", "--stop-seconds", "1.5"], env


def _run_killed(cmd, env, cwd, pattern, count, timeout_s=240) -> str:
    import re

    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True,
                            env=env, cwd=cwd)
    lines, seen, t0 = [], 0, time.monotonic()
    try:
        for line in proc.stderr:
            lines.append(line)
            if re.search(pattern, line):
                seen += 1
                if seen >= count:
                    proc.send_signal(signal.SIGKILL)
                    break
            if time.monotonic() - t0 > timeout_s:
                break
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
        proc.wait(30)
        proc.stderr.close()
    return "".join(lines)


@pytest.mark.parametrize("percent", sorted(KILL_AT))
def test_killed_wizard_resumes_without_recording_twice(qapp, tmp_path, percent):
    site_path = small_site(tmp_path / "small.json", stops=STOPS)
    db = tmp_path / "db.sqlite"
    cmd, env = _wizard(site_path, db, tmp_path)
    pattern, count = KILL_AT[percent]
    first = _run_killed(cmd, env, tmp_path, pattern, count)
    had_pairs, had_stops = stored(db, "wizard")  # what the killed run had kept
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    second = proc.stderr
    assert "resuming the run of small hall" in second
    p1, s1 = recorded(first)
    p2, s2 = recorded(second)
    # what was kept is not recorded again; the rest is recorded once
    assert had_pairs <= p1 and had_stops <= s1
    assert not (had_pairs & p2) and not (had_stops & s2), (had_pairs & p2, had_stops & s2)
    assert had_pairs | p2 == p1 | p2 and len(had_pairs | p2) == PAIRS
    assert had_stops | s2 == s1 | s2 and len(had_stops | s2) == STOPS
    # at most the one item being written at the kill is lost
    assert len(p1 - had_pairs) + len(s1 - had_stops) <= 1
    if percent >= 50:
        assert len(had_pairs) == PAIRS and not p2 and had_stops
    with CalibrationStore(db) as store:
        assert store.open_runs() == []  # the resumed run finished
    site = load_site(site_path)
    with open(tmp_path / "commissioning" / "anchors.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert {r["id"] for r in rows} == {d.id for d in site.devices if d.role == "anchor"}
    for r in rows:
        truth = site.device(r["id"]).position_m
        assert math.hypot(float(r["x"]) - truth[0], float(r["y"]) - truth[1]) < 0.10, r
