"""The whole commissioning without a GUI, over the real serial stack (``uwbc commission``).

Connect (identify every USB device, check them), device calibration (hardware-delay pairs,
clock offsets, the shipped bias shape; devices the database knows skip it), topology
discovery (anchor-to-anchor ranges and the tag at every stop), geometric alignment with the
survey, the uncertainty map, the exports and the database. The step rules are the same
:class:`app.core.site.flow.Flow` the wizard uses, and each step's procedure is the same step
controller (app.workflow.steps) the wizard's page renders: this module only drives them.

Every finished pair, tag stop and step is kept in the database (app.workflow.steps.resume):
the same command again, with the same database and output folder, resumes an interrupted
run without recording again what it had (``restart`` starts over).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from app.core.site.flow import MIN_RANGES_PER_LINK, Flow, PageId, Session, Verdict
from app.core.site.layout import load_site
from app.errors import InputError, LinkError, QualityError
from app.workflow import accept, report, verify
from app.workflow import devicecal as dc
from app.workflow.collect import Collector
from app.workflow.options import check_options
from app.workflow.simsite import SimulatedSite
from app.workflow.station import Station, identify
from app.workflow.steps import (ConnectStep, DeviceCalStep, ExportStep, RunProgress, SolveStep,
                                StepContext, StepOptions, SurveyStep, TopologyStep)
from app.workflow.steps.driver import SimHands, drive
from app.workflow.survey import check_file

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CommissionOptions:
    """Options of :func:`commission` (see ``uwbc commission --help``).

    speed : simulated seconds per real second. stop_seconds : time the tag stays at each
    stop [device seconds]. stops : indices of the site's tag stops to visit (None: all).
    """

    speed: float = 2.0
    stop_seconds: float = 3.0
    stops: tuple[int, ...] | None = None
    min_ranges_per_link: int = MIN_RANGES_PER_LINK
    pair_exchanges: int = dc.PAIR_EXCHANGES
    recalibrate: bool = False
    write_devices: bool = False
    reference_clock: str | None = None
    sigma_uwb_m: float | None = None
    max_sigma3_m: float | None = None
    heatmap_step_m: float | None = None
    device_offsets: bool = False                      # one range offset per device
    #: Seconds (host) to wait for a pair's or a stop's data before giving up.
    timeout_s: float = 60.0
    tag_height: tuple[float, float] | None = None     # (m, std m): the tag on a tripod
    #: Verification points CSV (id,x,y,z[,std_m]): the tag is put on each after the solve.
    verify_path: str | None = None
    #: Who commissioned the site (for the customer report).
    technician: str = ""
    #: Start again even when the database has an unfinished run for this site and folder.
    restart: bool = False


@dataclass
class CommissionReport:
    """What the commissioning produced."""

    out_dir: Path
    files: dict[str, Path] = field(default_factory=dict)
    session_id: int | None = None
    db_path: Path | None = None
    session: Session | None = None
    result: object = None
    map: object = None
    delays: object = None
    pairs: list = field(default_factory=list)
    clocks: dict = field(default_factory=dict)
    exchanges: int = 0
    lost: int = 0
    warnings: list[str] = field(default_factory=list)
    #: The survey judged against the ranges (app.core.site.acceptance.Acceptance).
    acceptance: object = None
    #: Verification points (app.workflow.verify.PointCheck), with --verify.
    verification: list | None = None


def _require(verdict: Verdict, what: str) -> None:
    if not verdict.ok:
        raise InputError(f"{what}: " + "; ".join(verdict.blockers))


class _Run:
    """One commissioning: the step controllers driven one after the other."""

    def __init__(self, site, check, out: Path, store, opts: CommissionOptions, say, stop) -> None:
        self.site, self.check, self.out, self.store, self.opts = site, check, out, store, opts
        self.say, self.stop = say, stop
        self.flow = Flow(min_ranges_per_link=opts.min_ranges_per_link, max_sigma3_m=opts.max_sigma3_m)
        self.session = Session(site=site.name, simulated=True)
        self.report = CommissionReport(out_dir=out, session=self.session,
                                       db_path=getattr(store, "path", None))
        self.sim = SimulatedSite(site, speed=opts.speed)
        self.hands = SimHands(self.sim)
        self.station: Station | None = None
        self.writer = None
        self.progress = RunProgress.open(store, "commission", site.name, str(out.resolve()),
                                         fresh=opts.restart)
        self.ctx: StepContext | None = None

    def _drive(self, step, span, error=LinkError):
        return drive(step, self.station, self.hands, say=self.say, span=span,
                     should_stop=self.stop, error=error)

    # --- 1. connect ----------------------------------------------------------------------
    def connect(self) -> None:
        s, opts, prog = self.session, self.opts, self.progress
        if prog.resumed:
            self.say(0.0, f"resuming the commissioning of {self.site.name} in {self.out} "
                     f"({prog.summary()}); --restart starts again")
        self.say(0.0, f"starting the simulated site {self.site.name} (speed {opts.speed:g}x)")
        ports = self.sim.start()
        self.say(0.02, f"identifying {len(ports)} USB devices")
        idents = identify(list(ports.values()))
        self.ctx = ctx = self.new_context()
        step = ConnectStep(ctx, order=[d.id for d in self.site.devices])
        step.start(0.0)
        step.identified(idents, use_database=not opts.recalibrate)
        if not step.same_devices_as_before():
            self.say(0.02, "other devices answer than when the run began: starting again")
            self.progress = prog = ctx.progress = self.fresh_progress()
            step.identified([], use_database=not opts.recalibrate)
        ok = step.accept()
        for m in step.take_messages():
            if m.level == "warning":
                self.report.warnings.append(m.text)
        _require(self.flow.check(PageId.CONNECT, s), "the devices cannot be commissioned")
        for d in s.devices:
            self.say(-1, f"{d.id:<6} {d.role:<8} EUI {d.eui64}  {d.board}  {d.firmware}  {d.uwb_config}"
                     + ("  (calibrated before)" if d.known_delay else ""))
        assert ok
        self.begin_session({})
        ranging = {d.id: d.port for d in s.devices if d.ranges}

        def on_link(dev: str, up: bool) -> None:
            s.set_connected(dev, up)
            self.say(-1, f"{dev}: link {'back' if up else 'lost; waiting for it to come back'}")

        self.station = Station(ranging, self.writer,
                               Collector(self.port_ids(), ctx.tags), on_link=on_link,
                               device_rate=opts.speed)
        self.station.start()
        ctx.station = self.station

    def new_context(self) -> StepContext:
        """The steps' shared context for this run's options (no station yet)."""
        opts = self.opts
        return StepContext(
            session=self.session, flow=self.flow, store=self.store, station=None,
            progress=self.progress,
            options=StepOptions(pair_exchanges=opts.pair_exchanges,
                                min_ranges_per_link=opts.min_ranges_per_link,
                                stop_dwell_s=opts.stop_seconds / opts.speed,
                                timeout_s=opts.timeout_s, recalibrate=opts.recalibrate,
                                write_devices=opts.write_devices,
                                reference_clock=opts.reference_clock,
                                sigma_uwb_m=opts.sigma_uwb_m, heatmap_step_m=opts.heatmap_step_m,
                                tag_height=opts.tag_height,
                                device_offsets=opts.device_offsets),
            avoid=self.sim.nlos_pairs())

    def fresh_progress(self) -> RunProgress:
        """A new resume record (the one found belongs to other devices)."""
        return RunProgress.open(self.store, "commission", self.site.name, str(self.out.resolve()),
                                fresh=True)

    def begin_session(self, meta: dict) -> None:
        """The database session of this run, and its journal."""
        s, prog = self.session, self.progress
        sid = self.store.begin_session(kind="commission", site=self.site.name,
                                       meta={"devices": {d.id: d.eui64 for d in s.devices},
                                             "simulated": True, "speed": self.opts.speed,
                                             "run": prog.run_id, "resumed": prog.resumed, **meta})
        self.report.session_id = self.ctx.store_session = sid
        self.writer = self.store.journal(sid)

    def port_ids(self) -> list[str]:
        """Devices whose own reports arrive on the station's ports."""
        return [d.id for d in self.session.devices]

    # --- 2. device calibration, 3. topology discovery ----------------------------------------
    def calibrate(self) -> None:
        step = DeviceCalStep(self.ctx)
        self._drive(step, (0.05, 0.36))
        _require(self.flow.check(PageId.DEVICE_CAL, self.session), "device calibration")
        self.report.delays, self.report.pairs = self.ctx.delays, self.ctx.pairs

    def topology(self) -> None:
        opts, ctx = self.opts, self.ctx
        stops = list(opts.stops) if opts.stops is not None else list(range(len(self.site.tag_path)))
        step = TopologyStep(ctx, stops)
        self._drive(step, (0.38, 0.78))
        self.report.clocks = getattr(step, "clocks", {})
        _require(self.flow.check(PageId.TOPOLOGY, self.session), "topology discovery")

    # --- 4. geometric alignment, 5. uncertainty, 6. export ------------------------------------
    def solve_and_export(self, renderer, reporter=None) -> None:
        ctx, say, s = self.ctx, self.say, self.session
        survey = SurveyStep(ctx)
        survey.set_survey(self.check)
        _require(self.flow.check(PageId.SURVEY, s), "survey")
        step = SolveStep(ctx)
        step.start(0.0)
        out = step.task.run(progress=lambda f, t: say(0.8 + 0.1 * f, f"solve: {t}"),
                            should_stop=self.stop)
        say(0.8, f"{out.rows} ranges over {out.data.n_rows} links between {len(ctx.anchors)} "
            f"anchors and {len(s.stops)} tag stops (one range scatters "
            f"{out.sigma_one_m:.3f} m" + (f"; {out.dropped} recorded while moving left out"
                                          if out.dropped else "") + ")")
        # acceptance gate: the survey against the ranges' own shape (app.workflow.accept)
        acc = out.acceptance
        self.report.acceptance = acc
        if acc is not None:
            for note in acc.notes:
                say(-1, note)
        if not out.result.success:
            raise QualityError(accept.summary(acc) if acc is not None and not acc.ok
                               else f"the solve did not succeed: {out.result.message}")
        self.report.result, self.report.map = out.result, out.map
        if acc is not None and not acc.ok:
            # a rejected survey is not the site's commissioning: the files say why, the
            # database keeps nothing of it, and commission() exits 1 naming the rows. The
            # verification points are still measured: they show where the survey is wrong.
            step.take(out)
            if self.opts.verify_path is not None:
                self.verify(out)
            self._write_rejected(out, renderer, reporter)
            return
        step.task_done(0.0, out)
        self._drive(step, (0.8, 0.92), error=QualityError)
        if self.opts.verify_path is not None:
            self.verify(out)
        exp = ExportStep(ctx, site=self.site, renderer=renderer,
                         extra={"acceptance": acc.to_dict()} if acc is not None else None)
        exp.export(self.out)
        files = self._drive(exp, (0.92, 1.0), error=QualityError)
        self._write_extras(files, out, reporter)
        self.report.files = files
        self.progress.save_state(ctx, PageId.EXPORT)
        self.progress.finish()
        say(1.0, f"{len(files)} files written to {self.out}")

    def _write_rejected(self, out, renderer, reporter) -> None:
        from app.workflow import exports

        acc = out.acceptance
        files = exports.write_all(self.out, out.result, out.map, data=out.data, renderer=renderer,
                                  pairs=self.ctx.pairs, delays=self.ctx.delays,
                                  calibrations=self.session.calibrations,
                                  extra={"acceptance": acc.to_dict()})
        self._write_extras(files, out, reporter)
        self.report.files = files
        self.say(1.0, f"{len(files)} files written to {self.out} (the survey was not accepted)")

    def _write_extras(self, files: dict, out, reporter) -> None:
        if self.report.verification is not None:
            files["verification"] = self.out / "verification.csv"
            verify.write_csv_file(files["verification"], self.report.verification)
        if reporter is not None:
            files["report"] = self.out / "report.pdf"
            reporter(files["report"], report.from_run(self, out.result, out.map,
                                                      files.get("heatmap_png")))

    def verify(self, out) -> None:
        """The tag on every verification point, located with the anchors' prior (eq. 17)."""
        o, ctx = self.opts, self.ctx
        self.report.verification = verify.run_points(
            verify.read_points(o.verify_path), out.result, self.sim, self.station, self.session,
            ctx.anchors, ctx.tags[0], ctx.bias_shape(), out.sigma_one_m,
            dwell_s=o.stop_seconds / o.speed, timeout_s=o.timeout_s, say=self.say, stop=self.stop)

    def close(self) -> None:
        if self.ctx is not None:
            self.report.warnings += [w for w in self.ctx.warnings if w not in self.report.warnings]
        st = self.station
        if st is not None:
            st.close()
            self.report.lost = st.lost
            self.report.exchanges = st.recorder.exchanges
        if self.writer is not None:
            self.writer.close()
        if self.report.session_id is not None:
            self.store.end_session(self.report.session_id, received=self.report.exchanges,
                                   lost=self.report.lost, meta={"warnings": self.report.warnings[:50]})
        self.sim.close()


def check_inputs(site_path, survey_path, out_dir, options: CommissionOptions | None = None):
    """The site, the checked survey and the output folder (created), or one InputError."""
    opts = options or CommissionOptions()
    site = load_site(site_path)
    anchors = [d.id for d in site.devices if d.role == "anchor"]
    check = check_file(survey_path, anchors)
    if check.problems:
        raise InputError(f"{survey_path}: {check.problems[0].text()}")
    if opts.stops is not None:
        bad = [k for k in opts.stops if not 0 <= k < len(site.tag_path)]
        if bad:
            raise InputError(f"--stops: stop {bad[0] + 1} does not exist (the site has "
                             f"{len(site.tag_path)} tag stops)")
    if opts.reference_clock is not None and opts.reference_clock not in [
            d.id for d in site.devices if d.role in ("anchor", "tag")]:
        raise InputError(f"--reference-clock {opts.reference_clock}: the site has no anchor or "
                         "tag with that id")
    if opts.verify_path is not None:
        verify.read_points(opts.verify_path)  # bad points: exit 2 before anything runs
    if not any(d.role == "tag" for d in site.devices) or not site.tag_path:
        raise InputError(f"{site.source}: the site has no tag with a tag path; topology "
                         "discovery needs a tag carried to several stops")
    check_options(site, opts)  # every option, before a device is touched
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"{out}: cannot create the output folder ({exc.strerror})") from None
    return site, check, out


def commission(site_path, survey_path, out_dir, store, options: CommissionOptions | None = None,
               *, progress: Callable[[float, str], None] | None = None,
               should_stop: Callable[[], bool] | None = None, renderer=None,
               reporter=None) -> CommissionReport:
    """Run every step on the simulated site; files into ``out_dir``, records into ``store``.

    ``progress(fraction, text)`` (fraction -1 for detail lines); ``renderer`` draws the
    heatmap PNG (app.gui.heatmap_image.render_png; None: no PNG); ``reporter(path, content)``
    writes report.pdf (app.gui.report.write_pdf; None: no report). A site with radio-only
    devices runs the gateway steps (app.workflow.gateway).

    Raises InputError (bad site, survey or options: before anything runs), LinkError (a
    device that does not answer), QualityError (after writing everything, when the worst
    covered 3-sigma error exceeds ``options.max_sigma3_m``).
    """
    opts = options or CommissionOptions()
    site, check, out = check_inputs(site_path, survey_path, out_dir, opts)
    from app.workflow.gateway import GatewayRun, radio_only

    run = (GatewayRun if radio_only(site) else _Run)(site, check, out, store, opts,
                                                       progress or (lambda f, t: None),
                                                       should_stop or (lambda: False))
    try:
        run.connect()
        run.calibrate()
        run.topology()
        run.solve_and_export(renderer, reporter)
    finally:
        run.close()
    report = run.report
    accept.final_checks(report, f"results written to {out}")  # acceptance, verification
    worst = report.map.worst_sigma3_m
    if opts.max_sigma3_m is not None and not (worst <= opts.max_sigma3_m):
        raise QualityError(f"the worst covered 3-sigma error is {worst:.3f} m, above --max-sigma3 "
                           f"{opts.max_sigma3_m:g} m (results written to {out})")
    return report

