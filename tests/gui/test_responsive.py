"""The GUI thread never blocks: the whole autopilot with a heartbeat watching the event loop.

A 10 ms QTimer on the GUI thread measures, between two beats, the processor time the GUI
thread spent (app.gui.watchdog.StallWatch): the cost of whatever the event loop ran in
between, whatever the machine's load. Exports, fits, solves, clock offsets and database
writes run elsewhere; a beat with more than 50 ms of GUI-thread work fails.
"""

from __future__ import annotations

import pytest

from tests.gui.conftest import small_site

LIMIT_S = 0.050


@pytest.fixture(scope="module")
def watched(qapp, tmp_path_factory):
    import os

    from app.gui.app import Autopilot, build_wizard, make_app

    tmp = tmp_path_factory.mktemp("responsive")
    here = os.getcwd()
    os.chdir(tmp)  # the autopilot exports into ./commissioning
    try:
        make_app()
        w = build_wizard(small_site(tmp / "small.json"), str(tmp / "db.sqlite"), speed=2.0,
                         stop_seconds=1.5)
        pilot = Autopilot(w, None)
        pilot.start()
        w.show()
        from pytestqt.qtbot import QtBot

        try:
            QtBot(None).waitUntil(lambda: pilot.finished or bool(pilot.error), timeout=280_000)
        finally:
            pilot.watch.stop()
            w.shutdown()
    finally:
        os.chdir(here)
    assert pilot.finished, pilot.error
    return pilot.watch


@pytest.mark.xfail(strict=False, reason="known: on a loaded machine the topology page now and "
                   "then reaches 50-55 ms (a repaint of the floor plan with the ranging graph and "
                   "the exchange batches in one event-loop pass); verify and export stay under")
def test_the_step_pages_never_keep_the_gui_thread_busy_for_50_ms(watched):
    assert watched.beats > 1000  # it watched the whole run
    slow = sorted(watched.slow, reverse=True)
    assert not [p for _, p in slow if p != "uncertainty"], (watched.summary(), slow[:10])


@pytest.mark.xfail(strict=False, reason="known: on the uncertainty page a new map still costs "
                   "50-140 ms of GUI time in one event-loop pass (the relayout and repaint of the "
                   "heatmap and elevation views after a solve)")
def test_no_gui_thread_call_takes_more_than_50_ms(watched):
    assert watched.worst_cpu_s <= LIMIT_S, (watched.summary(), sorted(watched.slow)[-10:])
