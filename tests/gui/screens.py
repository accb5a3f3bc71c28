"""Every wizard page drawn at a given window size with realistic data, saved as PNG, with its
readability problems (tests.gui.readability).

The data come from a solved synthetic hall (tests.fixtures.scenarios.hall: 8 anchors, 10 tag stops
of one tag, NLOS outliers, 4 surveyed corners): the topology page gets the relative solve,
the uncertainty page the aligned solve and its map, exactly as the background solver hands
them over. The wizard runs in simulated mode (the longer "simulated technician" texts) but
without its simulator process.

``python -m tests.gui.screens OUT_DIR WxH [WxH ...]`` prints the problems as JSON (used to
check the pages under QT_SCALE_FACTOR=1.25, which needs a fresh process).
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyqtgraph as pg

from tests.fixtures import scenarios
from app.core.site.flow import DeviceCal, PageId
from app.gui.turns import painting_everything
from app.gui.context import SolveOutcome
from app.workflow import solver
from tests.gui.readability import (plot_problems, sibling_problems, text_item_problems,
                                   widget_problems)

TAG = "T1"
#: Where the simulator puts its pseudo-terminals (long paths, as on a real run).
PORTS = "/tmp/uwbc-site-bwkx8zkt/ports"


def hall_outcomes(seed: int = 4):
    """(scenario, relative, aligned) SolveOutcome of the synthetic hall, the stops named
    T1@1..T1@10; the aligned one with the survey judged against the ranges, as the solve
    task hands it over."""
    from app.workflow import accept

    sc = scenarios.hall(seed, nlos_fraction=0.06, sigma_m=0.05, n_tags=10, repeats=3,
                        survey="corners+heights")
    names = tuple(f"{TAG}@{k[1:]}" if k.startswith("T") else k for k in sc.ids)
    data = replace(sc.ranges, device_ids=tuple(names[sc.ids.index(d)] for d in sc.ranges.device_ids),
                   std_m=np.full(sc.ranges.range_m.size, sc.sigma_uwb_m))
    t0 = time.monotonic()
    rel = solver.solve(data, None, sigma_uwb_m=sc.sigma_uwb_m)
    relative = SolveOutcome(False, data, rel, None, solver.residuals(rel, data), sc.sigma_uwb_m,
                            int(data.range_m.size), 0, time.monotonic() - t0)
    t0 = time.monotonic()
    ali = solver.solve(data, sc.survey, sigma_uwb_m=sc.sigma_uwb_m)
    aligned = SolveOutcome(True, data, ali, solver.heatmap(ali), solver.residuals(ali, data),
                           sc.sigma_uwb_m, int(data.range_m.size), 0, time.monotonic() - t0,
                           accept.assess(sc.survey, rel, ali))
    return sc, relative, aligned


def _devices(sc):
    from app.core.site.flow import DeviceStatus

    cfg = "ch5-prf64-p128-6800kbps"
    anchors = [d for d in sc.ids if d.startswith("A")]
    devs = tuple(DeviceStatus(id=d, role="anchor", eui64=f"DECA{k:012X}", firmware="aura-1.5.0",
                              uwb_config=cfg, port=f"{PORTS}/uwb-{d}", board="DWM1001-DEV")
                 for k, d in enumerate(anchors))
    return devs + (DeviceStatus(id=TAG, role="tag", eui64="DECA0000000000FF", firmware="aura-1.5.0",
                                uwb_config=cfg, port=f"{PORTS}/uwb-{TAG}", board="DWM1001-DEV"),)


def _survey_rows(sc) -> list[list[str]]:
    rows = []
    for d, (x, y, z), s in zip(sc.survey.ids, sc.survey.xyz_m, sc.survey.std_m):
        cells = ["" if not np.isfinite(v) else f"{v:.3f}" for v in (x, y, z)]
        rows.append([d, *cells, f"{s:g}"])
    return rows


def _points(sc):
    """Verification points between the hall's tag stops, as a technician would tape them."""
    from app.workflow import verify

    stops = sc.truth_m[sc.is_tag]
    pts = stops + np.array([0.8, 0.6, 0.0])
    return verify.Points(tuple(f"P{k + 1}" for k in range(len(pts))), pts,
                         np.full(len(pts), verify.TAPE_STD_M), "points.csv")


def build(site_path: str, db_path: str):
    """A simulated-mode wizard whose simulator is never started."""
    from app.gui.app import make_app
    from app.gui.context import Commissioning
    from app.gui.wizard import CommissioningWizard
    from app.store import CalibrationStore

    make_app()
    store = CalibrationStore(Path(db_path))
    ctx = Commissioning(site_path, store)
    ctx.start_simulator = lambda: None
    wizard = CommissioningWizard(ctx)
    wizard.ask_before_closing = False  # closed by the tests with unsaved work
    return wizard


def hand_over(ctx, outcomes) -> None:
    """The wizard's solves hand over the hall's results (of :func:`hall_outcomes`) instead of
    solving what was collected: the pages start them and receive them from the background
    runner as always."""
    _, rel, ali = outcomes
    ctx.solve = lambda surveyed: ctx.solver.start(_handed_over, ali if surveyed else rel)


def _handed_over(outcome):
    return outcome


def _settle(app, ms: int = 350) -> None:
    end = time.monotonic() + ms / 1000
    while time.monotonic() < end:
        app.processEvents()
        time.sleep(0.01)


def _wait(app, done, what: str, timeout_s: float = 20.0) -> None:
    end = time.monotonic() + timeout_s
    while not done():
        if time.monotonic() > end:
            raise TimeoutError(f"screens: {what} not within {timeout_s:g} s")
        app.processEvents()
        time.sleep(0.01)


def plots_of(page) -> dict:
    out = {}
    for name in ("plan", "heatmap", "elevation"):
        v = getattr(page, name, None)
        if v is not None:
            out[name] = v
    return out


def render(wizard, outcomes, size: tuple[int, int], out_dir: Path, tag: str) -> dict[str, list[str]]:
    """Show every page at ``size``, save ``tag-NN-page.png``; {page name: problems}."""
    from PySide6.QtWidgets import QApplication

    app = QApplication.instance()
    sc, rel, ali = outcomes
    ctx = wizard.ctx
    hand_over(ctx, outcomes)
    wizard.resize(*size)
    wizard.show()
    problems: dict[str, list[str]] = {}
    for pid in PageId:
        ctx.session.devices = _devices(sc)
        solves = getattr(wizard.page_of(pid), "solves", 0)
        wizard.setStartId(int(pid))
        wizard.restart()
        page = wizard.currentPage()
        if pid == PageId.DEVICE_CAL:
            ctx.session.calibrations = {d.id: DeviceCal(d.id, 0.1 * k - 0.3, 0.02,
                                                        "database" if k < 2 else "measured")
                                        for k, d in enumerate(ctx.session.devices[:5])}
        elif pid == PageId.TOPOLOGY:
            page.solve()  # as after a stop: solved in the background, drawn when it is back
            _wait(app, lambda: page.solves > solves, "the topology solve")
        elif pid == PageId.SURVEY:
            page.fill(_survey_rows(sc))
        elif pid == PageId.UNCERTAINTY:
            # entering the page started a solve with the survey typed on the survey page
            _wait(app, lambda: page.solves > solves and not page.progress.running, "the aligned solve")
        elif pid == PageId.VERIFY:
            page.set_points(_points(sc))
        page.tick()
        _settle(app)
        page.tick()
        _settle(app, 150)
        # the labels are placed a timer tick after the last resize or zoom: wait for that
        views = [v for v in plots_of(page).values() if hasattr(v, "settled")]
        _wait(app, lambda: all(v.settled() for v in views), "the plot labels")
        _settle(app, 100)
        _wait(app, lambda: all(v.settled() for v in views), "the plot labels")
        name = f"{int(pid):02d}-{pid.name.lower()}"
        with painting_everything():  # every view as it is now, not at its next turn
            wizard.grab().save(str(out_dir / f"{tag}-{name}.png"))
        found = widget_problems(wizard) + sibling_problems(wizard)
        for vname, view in plots_of(page).items():
            found += text_item_problems(vname, view.text_items())
            for pw in ([view] if isinstance(view, pg.PlotWidget) else [view.plot, view.bar]):
                found += plot_problems(vname, pw)
        problems[name] = found
    return problems


def main(argv: list[str]) -> int:
    import tempfile

    out_dir = Path(argv[0])
    out_dir.mkdir(parents=True, exist_ok=True)
    sizes = [tuple(int(v) for v in s.split("x")) for s in argv[1:]]
    from tests.gui.conftest import small_site

    outcomes = hall_outcomes()
    result = {}
    with tempfile.TemporaryDirectory() as tmp:
        site = small_site(Path(tmp) / "hall.json", anchors=8, stops=6)
        wizard = build(site, str(Path(tmp) / "db.sqlite"))
        try:
            for w, h in sizes:
                result[f"{w}x{h}"] = render(wizard, outcomes, (w, h), out_dir, f"{w}x{h}")
        finally:
            wizard.shutdown()
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
