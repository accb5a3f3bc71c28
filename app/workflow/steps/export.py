"""Step 6 controller: the commissioning's files and its records in the database.

:func:`export_task` writes the nine files (app.workflow.exports) and saves the site and the
result to the database; the wizard runs it in the background runner, the CLI directly.
"""

from __future__ import annotations

from pathlib import Path

from app.core.site.flow import PageId
from app.workflow import exports, solver
from app.workflow.steps.base import Step, Task


def export_task(out_dir, outcome, *, store, site, survey_check, devices, session_id, pairs,
                delays, calibrations, renderer=None, which=None, site_name: str = "site",
                extra=None, progress=None, should_stop=None) -> dict:
    """Write the files into ``out_dir`` and the records into ``store``; {kind: path}.

    ``site`` None (real devices, no site file): only the result is saved, under ``site_name``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = exports.write_all(out, outcome.result, outcome.map, data=outcome.data,
                              renderer=renderer, pairs=pairs, delays=delays,
                              calibrations=calibrations, which=which, extra=extra)
    if store is not None and site is not None:
        exports.save_to_store(store, site, outcome.result, survey_check, devices, session_id)
    elif store is not None:
        store.save_commissioning(site_name or "site", solver.result_document(outcome.result),
                                 session=session_id)
    return files


class ExportStep(Step):
    """Files into a folder, records into the database."""

    page_id = PageId.EXPORT

    def __init__(self, ctx, site=None, renderer=None, extra=None) -> None:
        super().__init__(ctx)
        self.site = site
        self.renderer = renderer
        #: More top-level entries of result.json (e.g. the acceptance verdict).
        self.extra = extra
        self.files: dict = {}

    def export_task(self, out_dir, which=None) -> Task:
        ctx = self.ctx
        return Task("export", export_task, (out_dir, ctx.solve),
                    {"store": ctx.store, "site": self.site, "survey_check": ctx.survey,
                     "devices": ctx.session.devices, "session_id": ctx.store_session,
                     "pairs": list(ctx.pairs), "delays": ctx.delays,
                     "calibrations": dict(ctx.session.calibrations), "renderer": self.renderer,
                     "which": which, "site_name": ctx.session.site or "site",
                     "extra": self.extra,
                     "progress": None, "should_stop": None})

    def export(self, out_dir, which=None) -> None:
        """Ask for the export (the driver runs :attr:`task`)."""
        if self.ctx.solve is None:
            self.fail("no aligned result to export yet")
            return
        self.started = True
        self.done = False
        self.failed = ""
        self.progress = (0.0, f"writing the files to {out_dir} ...")
        self.task = self.export_task(out_dir, which)

    def task_done(self, now: float, value: dict) -> None:
        super().task_done(now, value)
        self.files = dict(value)
        self.ctx.session.exported = tuple(str(p) for p in self.files.values())
        self.progress = (1.0, f"{len(self.files)} files written")
        self.finish(self.files)
