"""Resuming ``uwbc commission`` after ``kill -9``, checked against the site's ground truth.

A run is killed at 20, 50 and 80 % of its progress, then the same command is started again
with the same database and output folder. It must finish, record no pair and no tag stop a
second time (each one recorded exactly once over both runs, every one recorded), store each
device's hardware delay and clock offset once, and give a result as good as an
uninterrupted run: free anchors within 0.10 m of the truth horizontally and inside their
predicted 3-sigma ellipsoids. Speed (the resumed run's time) is in tests/bench/bench_resume.py.
"""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest

from app.core.site.layout import load_site
from app.resources import DEMO_SITE
from app.store import CalibrationStore
from tests.workflow.resumehelp import recorded, run_killed_at, run_to_end, stored

#: chi-square quantile for 3 degrees of freedom at 99.73 % (the "3-sigma" ellipsoid).
CHI2_3_3SIGMA = 14.16
PAIRS = 15   # the demo hall's plan: a triangle and two partners for each further device
STOPS = 10


@pytest.fixture(scope="module")
def killed_at_20(tmp_path_factory):
    """A run killed at 20 %, kept as the kill left it: restore() puts that state back.

    The interrupted run is known by its output folder, so the state goes back to the same
    paths each time (the files byte for byte, the database's journal included); two tests
    start from it, each as if it had killed the run itself.
    """
    tmp = tmp_path_factory.mktemp("killed20")
    here, kept = tmp / "run", tmp / "kept"
    first, _ = run_killed_at(here / "out", here / "calibration.db", 20)
    shutil.copytree(here, kept, symlinks=True)

    def restore():
        shutil.rmtree(here)
        shutil.copytree(kept, here, symlinks=True)
        return here / "out", here / "calibration.db", first

    return restore


@pytest.mark.parametrize("percent", [20, 50, 80])
def test_killed_run_resumes_without_recording_twice(request, tmp_path, percent):
    if percent == 20:
        out, db, first = request.getfixturevalue("killed_at_20")()
    else:
        out, db = tmp_path / "out", tmp_path / "calibration.db"
        first, _ = run_killed_at(out, db, percent)
    assert not (out / "result.json").exists()
    had_pairs, had_stops = stored(db, "commission")
    assert had_pairs == recorded(first)[0]  # headless, a pair is said once it is stored
    proc, _ = run_to_end(out, db)
    assert proc.returncode == 0, proc.stderr[-3000:]
    second = proc.stderr
    assert "resuming the commissioning" in second
    p1, s1 = recorded(first)
    p2, s2 = recorded(second)
    # nothing recorded twice, nothing missing
    assert not (p1 & p2) and not (s1 & s2), (p1 & p2, s1 & s2)
    assert len(p1 | p2) == PAIRS and len(s1 | s2) == STOPS
    if percent >= 50:
        assert len(p1) == PAIRS and not p2 and s1  # killed during the topology
        assert f"{PAIRS} of {PAIRS} pairs recorded before" in second
    if s1:
        assert f"{len(s1)} tag stop(s) recorded before" in second
    site = load_site(DEMO_SITE)
    with CalibrationStore(db) as store:
        runs = store.open_runs()
        assert runs == []  # finished
        for d in site.usb_devices:
            if d.role in ("anchor", "tag"):
                assert len(store.hw_delay_history(d.eui64)) == 1, d.id
                assert len(store.clock_history(d.eui64)) == (0 if d.id == "A1" else 1), d.id
    _check_quality(site, json.loads((out / "result.json").read_text()))


def _check_quality(site, doc) -> None:
    free = 0
    for d in doc["devices"]:
        if d["role"] != "anchor":
            continue
        err = np.array(d["position"]) - np.array(site.device(d["id"]).position_m)
        cov = np.array(d["covariance"])
        assert float(err @ np.linalg.solve(cov, err)) < CHI2_3_3SIGMA, (d["id"], err)
        assert math.hypot(err[0], err[1]) < 0.10, (d["id"], err)
        free += d["id"] in ("A5", "A6", "A7", "A8")
    assert free == 4


def test_restart_starts_again(killed_at_20):
    """--restart ignores the interrupted run: every pair is recorded again."""
    out, db, _ = killed_at_20()
    with CalibrationStore(db) as store:
        assert store.open_runs("commission")  # there is an interrupted run to ignore
    proc, _ = run_to_end(out, db, "--restart", "--recalibrate", "--stops", "1-4")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "resuming" not in proc.stderr
    pairs, stops = recorded(proc.stderr)
    assert len(pairs) == PAIRS and len(stops) == 4
