"""Shared test set-up: headless Qt, fixed seeds, paths to the shared real data."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# Before anything imports Qt.
os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")

ROOT = Path(__file__).resolve().parent.parent


def shared_dir() -> Path:
    """The shared folder beside the checkout (``../shared``), or ``$UWBC_SHARED``."""
    env = os.environ.get("UWBC_SHARED")
    return Path(env) if env else ROOT.parent / "shared"


@pytest.fixture(scope="session")
def realdata() -> Path:
    """Folder of the real DW1000 data sets; the suite requires it (CI has it)."""
    p = shared_dir() / "realdata"
    if not p.is_dir():
        pytest.fail(f"real data not found at {p}: set UWBC_SHARED to the shared folder")
    return p


@pytest.fixture(autouse=True)
def _qt_objects_die_in_their_test(request):
    """What a Qt test left for the garbage collector is collected before the next test starts.

    Left to Python's garbage collector, a pyqtgraph plot can be collected in the middle of a
    later test, and Qt then calls a virtual method of a label whose Python half is already gone
    (pyqtgraph issue 472): the traceback lands in whichever test happens to be running.
    """
    yield
    import sys

    if "qtbot" not in request.fixturenames or "PySide6.QtWidgets" not in sys.modules:
        return
    import gc

    gc.collect()  # no forced deletion of Qt objects here: module-scoped wizards live on


@pytest.fixture(scope="session")
def demo_commission(tmp_path_factory):
    """One ``uwbc commission`` of the demo site with its survey, shared by the test session.

    Options DEMO_FAST, the tag also put on the verification points (DEMO_POINTS) after the
    solve, a technician named for the report. Several modules only inspect what this run
    wrote (files, database, journal): it runs once. {"out", "db", "proc", "points"}; a test
    that writes into the database takes a copy (tests.helpers.copy_db).
    """
    from app.resources import DEMO_SITE, DEMO_SURVEY
    from tests.helpers import DEMO_FAST, run_uwbc, write_points

    tmp = tmp_path_factory.mktemp("commission")
    out, db = tmp / "out", tmp / "calibration.db"
    points = write_points(tmp / "points.csv")
    proc = run_uwbc("commission", "--simulate", DEMO_SITE, "--survey", DEMO_SURVEY, "-o", out,
                    "--db", db, "--verify", points, "--technician", "R. Installer", *DEMO_FAST,
                    timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return {"out": out, "db": db, "proc": proc, "points": points}
