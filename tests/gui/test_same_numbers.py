"""One recorded journal, replayed through the wizard's path and through ``uwbc commission``'s.

The journal is what a real ``uwbc commission`` run kept in its database (every tag stop with
the ranges up to its end, the calibrations in force). The CLI path solves it with the step
controller as ``uwbc commission`` does; the wizard path puts the same exchanges into the
wizard's collector and lets its background runner solve them, as the uncertainty page does.
Both must give the same anchors within 1 mm, and both must be as good as the commissioning
asks: free anchors within 0.10 m of the truth horizontally, >= 90 % inside 3-sigma.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.core.site.flow import Flow, Session
from app.core.site.layout import load_site
from app.resources import DEMO_SITE, DEMO_SURVEY
from app.store import CalibrationStore
from app.workflow.collect import Collector
from app.workflow.steps import RunProgress, SolveStep, StepContext
from app.workflow.survey import check_file
from tests.helpers import copy_db

CHI2_3_3SIGMA = 14.16


@pytest.fixture(scope="module")
def journal(demo_commission, tmp_path_factory):
    """The journal of the shared demo run (tests/conftest.py: demo_commission), in a copy of
    its database."""
    db = copy_db(demo_commission["db"], tmp_path_factory.mktemp("journal") / "db.sqlite")
    store = CalibrationStore(db)
    run_id = store._conn().execute("SELECT id FROM commission_runs").fetchone()[0]
    prog = RunProgress(store, run_id)
    col = Collector([], ["T1"])
    for _, _, chunk in prog.stops():
        col.add_exchanges(chunk)
    yield {"store": store, "ex": col.snapshot(), "cals": prog.calibrations(),
           "devices": prog.devices()}
    store.close()


def _cli_path(j, check):
    session = Session(site="demo", devices=j["devices"], calibrations=dict(j["cals"]))
    ctx = StepContext(session=session, flow=Flow(), store=j["store"], station=None,
                      exchanges=j["ex"], survey=check)
    step = SolveStep(ctx)
    step.start(0.0)
    out = step.task.run()
    step.task_done(0.0, out)
    assert step.done, step.failed
    return out


def _wizard_path(j, check, qtbot, tmp_path):
    from app.gui.context import Commissioning

    ctx = Commissioning(None, CalibrationStore(tmp_path / "w.sqlite"))
    try:
        ctx.session.devices = j["devices"]
        ctx.session.calibrations = dict(j["cals"])
        ctx.steps.shape = j["store"].default_bias(ctx.uwb_config)
        ctx.collector = Collector([d.id for d in j["devices"]], ["T1"])
        ctx.collector.add_exchanges(j["ex"])
        ctx.survey_check = check
        with qtbot.waitSignal(ctx.solver.finished, timeout=120_000) as blocker:
            ctx.solve(surveyed=True)  # in the background runner, as the uncertainty page does
        ctx.take_outcome(blocker.args[1])
        return ctx.aligned
    finally:
        ctx.shutdown()


def test_wizard_and_cli_give_the_same_anchors(journal, qtbot, tmp_path):
    check = check_file(DEMO_SURVEY, [d.id for d in journal["devices"] if d.role == "anchor"])
    cli = _cli_path(journal, check)
    gui = _wizard_path(journal, check, qtbot, tmp_path)
    assert cli.result.success and gui.result.success
    ids = [i for i, r in zip(cli.result.ids, cli.result.roles) if r == "anchor"]
    assert len(ids) == 8
    pos_cli = {i: cli.result.positions_m[k] for k, i in enumerate(cli.result.ids)}
    pos_gui = {i: gui.result.positions_m[k] for k, i in enumerate(gui.result.ids)}
    for i in ids:
        assert np.linalg.norm(pos_cli[i] - pos_gui[i]) < 0.001, i
    assert gui.map.worst_sigma3_m == pytest.approx(cli.map.worst_sigma3_m, abs=1e-4)
    # and as good as the commissioning asks, against the site's truth
    site = load_site(DEMO_SITE)
    inside, free = 0, 0
    for k, i in enumerate(cli.result.ids):
        if cli.result.roles[k] != "anchor":
            continue
        err = cli.result.positions_m[k] - np.array(site.device(i).position_m)
        inside += float(err @ np.linalg.solve(cli.result.marginals_m2[k], err)) < CHI2_3_3SIGMA
        if i in ("A5", "A6", "A7", "A8"):  # surveyed by height only
            free += 1
            assert math.hypot(err[0], err[1]) < 0.10, (i, err)
    assert free == 4 and inside / len(ids) >= 0.9
