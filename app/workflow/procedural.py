"""The procedural commissioning run that the gateway steps build on (app/workflow/gateway.py).

The USB commissioning (app/workflow/commission.py) drives the step controllers of
app/workflow/steps; the gateway flow (bench, pairs with one device on USB, topology through
a listener) still runs these procedures, with the acceptance gate, verification and report
of the USB flow. Moving the gateway steps onto the controllers removes this module.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from app.core.flow import MIN_ANCHORS_PER_STOP, Flow, PageId, Session, Verdict
from app.errors import InputError, LinkError, QualityError
from app.workflow import accept, exports, report, solver, verify
from app.workflow import devicecal as dc
from app.workflow import ranges as rg
from app.workflow.collect import Collector
from app.workflow.simsite import SimulatedSite
from app.workflow.station import Station, identify, remember_devices, statuses
from app.workflow.commission import CommissionReport

log = logging.getLogger(__name__)


def _require(verdict: Verdict, what: str) -> None:
    if not verdict.ok:
        raise InputError(f"{what}: " + "; ".join(verdict.blockers))


class ProceduralRun:
    """One commissioning: the state shared by its steps."""

    def __init__(self, site, check, out: Path, store, opts: CommissionOptions, say, stop) -> None:
        self.site, self.check, self.out, self.store, self.opts = site, check, out, store, opts
        self.say, self.stop = say, stop
        self.anchors = [d.id for d in site.devices if d.role == "anchor"]
        self.tags = [d.id for d in site.devices if d.role == "tag"]
        self.flow = Flow(min_ranges_per_link=opts.min_ranges_per_link, max_sigma3_m=opts.max_sigma3_m)
        self.session = Session(site=site.name, simulated=True)
        self.report = CommissionReport(out_dir=out, session=self.session,
                                       db_path=getattr(store, "path", None))
        self.sim = SimulatedSite(site, speed=opts.speed)
        self.station: Station | None = None
        self.ranging_now: set[str] = set()

    # --- 1. connect --------------------------------------------------------------------
    def connect(self) -> None:
        s, opts = self.session, self.opts
        self.say(0.0, f"starting the simulated site {self.site.name} (speed {opts.speed:g}x)")
        ports = self.sim.start()
        self.say(0.02, f"identifying {len(ports)} USB devices")
        idents = identify(list(ports.values()))
        s.devices = statuses(idents, None if opts.recalibrate else self.store)
        verdict = self.flow.check(PageId.CONNECT, s)
        _require(verdict, "the devices cannot be commissioned")
        self.report.warnings += list(verdict.warnings)
        remember_devices(self.store, idents)
        for d in s.devices:
            self.say(-1, f"{d.id:<6} {d.role:<8} EUI {d.eui64}  {d.board}  {d.firmware}  {d.uwb_config}"
                     + ("  (calibrated before)" if d.known_delay else ""))
        self.config = idents[0].info.config
        self.cfg_key = s.devices[0].uwb_config
        self.ranging = {d.id: d for d in s.devices if d.ranges}
        sid = self.store.begin_session(kind="commission", site=self.site.name,
                                       meta={"devices": {d.id: d.eui64 for d in s.devices},
                                             "simulated": True, "speed": opts.speed})
        self.report.session_id = sid
        self.writer = self.store.journal(sid)
        self.data = Collector([d.id for d in s.devices], self.tags)

        def on_link(dev: str, up: bool) -> None:
            s.set_connected(dev, up)
            self.say(-1, f"{dev}: link {'back' if up else 'lost; waiting for it to come back'}")

        self.station = Station({d.id: d.port for d in self.ranging.values()}, self.writer,
                               self.data, on_link=on_link, device_rate=opts.speed)
        self.station.start()
        self.ranging_now = set(self.ranging)

    def port_ids(self) -> list[str]:
        """Devices whose own reports arrive on the station's ports."""
        return [d.id for d in self.session.devices]

    def set_ranging(self, active: set[str]) -> None:
        """Only ``active`` devices range (a pair on the bench; everything when mounted)."""
        for dev in self.ranging:
            on = dev in active
            if on != (dev in self.ranging_now):
                client = self.station.client(dev)
                if on:
                    client.start_ranging()
                else:
                    client.stop_ranging()
        self.ranging_now = set(active)

    # --- 2. device calibration -----------------------------------------------------------
    def calibrate(self) -> None:
        s, opts, st, store = self.session, self.opts, self.station, self.store
        self.shape = store.default_bias(self.cfg_key)
        known = {}
        for d in self.ranging.values():
            if d.known_delay:
                cal = store.current_calibration(d.eui64, self.cfg_key)
                known[d.id] = (cal.hw_delay.delay_ns, cal.hw_delay.std_ns or float("nan"))
        if known:
            self.say(0.05, f"{', '.join(sorted(known))}: hardware delay known from the database "
                     f"for {self.cfg_key}; not calibrated again (--recalibrate to redo)")
        distance = dc.suggested_pair_distance_m(self.config.prf_mhz, self.config.tx_power_db)
        pairs = dc.plan_pairs(list(self.ranging), list(known), avoid=self.sim.nlos_pairs())
        recs = []
        for k, (a, b) in enumerate(pairs):
            if self.stop():
                raise KeyboardInterrupt
            self.say(0.05 + 0.3 * k / max(1, len(pairs)),
                     f"device calibration: pair {k + 1}/{len(pairs)}: {b} placed {distance:g} m from {a}")
            self.set_ranging({a, b})
            self.sim.place_pair(a, b, distance)
            since = time.monotonic() + self.data.settle_s
            true_m = self.sim.laser(a, b)
            done = st.run_until(lambda: dc.pair_count(self.data.snapshot(), a, b, since, true_m)
                                >= opts.pair_exchanges, opts.timeout_s, self.stop)
            rec = dc.pair_recording(self.data.snapshot(), a, b, true_m, since)
            self.sim.mount(b)
            if not done and rec.n < 5:
                raise LinkError(f"pair {a}-{b}: only {rec.n} exchanges in {opts.timeout_s:g} s; "
                                "are both devices powered and ranging?")
            ok, msg = dc.regime_message(rec, self.config.prf_mhz)
            if not ok:
                self.report.warnings.append(msg)
            self.say(-1, f"{a}-{b}: laser {true_m:.3f} m, {rec.n} exchanges, median "
                     f"{_median(rec.measured_m):.3f} m at {_median(rec.rssi_dbm):.1f} dBm")
            recs.append(rec)
        self.set_ranging(set(self.ranging))
        result = dc.estimate(recs, self.shape, {d: v[0] for d, v in known.items()}) if recs else None
        if result is not None:
            self.report.warnings += list(result.warnings)
        self.report.delays, self.report.pairs = result, recs
        if not recs:
            self.report.warnings.append(exports.pairs_note(recs))
            self.say(-1, exports.pairs_note(recs))
        s.calibrations = dc.calibrations(s.devices, result, known, {}, "")
        _require(self.flow.check(PageId.DEVICE_CAL, s), "device calibration")
        n = dc.save(store, s.devices, s.calibrations, {}, clock_kind="", clock_reference="",
                    site=self.site.name, session=self.report.session_id)
        for c in s.calibrations.values():
            self.say(-1, f"{c.id:<6} hw delay {c.delay_ns:+.3f} +- {c.std_ns:.3f} ns ({c.source})")
        self.say(0.36, f"device calibration stored in the database ({n} records)")

    def clocks(self, ex) -> None:
        """Clock offsets of every ranging device from the exchanges' own ratios (eq. 5)."""
        s, opts = self.session, self.opts
        ref = opts.reference_clock or next(iter(self.ranging))
        kind = "absolute" if opts.reference_clock else "relative"
        clocks = dc.clock_offsets(ex, ref)
        self.report.clocks = clocks
        s.calibrations = {k: replace(c, clock_ppm=clocks[k].clock_ppm if k in clocks else
                                     (0.0 if k == ref else None), clock_kind=kind)
                          for k, c in s.calibrations.items()}
        dc.save(self.store, s.devices, {}, clocks, clock_kind=kind, clock_reference=ref,
                site=self.site.name, session=self.report.session_id)
        what = "absolute (reference clock on" if kind == "absolute" else "relative to"
        self.say(-1, f"clock offsets {what} {ref}{')' if kind == 'absolute' else ''}: " + ", ".join(
            f"{d} {c.clock_ppm:+.3f}" for d, c in clocks.items()) + " ppm")
        if opts.write_devices:
            for c in s.calibrations.values():
                if c.source == "measured":
                    self.station.client(c.id).write_calibration(
                        dc.device_record(c, self.config.channel, self.config.prf_mhz, self.shape))
            self.say(-1, "calibrations written into the devices' memory")

    # --- 3. topology discovery -------------------------------------------------------------
    def topology(self):
        s, opts, st = self.session, self.opts, self.station
        topo = Collector(self.port_ids(), self.tags)
        st.set_collector(topo)
        tag = self.tags[0]
        stops = list(opts.stops) if opts.stops is not None else list(range(len(self.site.tag_path)))
        dwell = opts.stop_seconds / opts.speed
        need = min(len(self.anchors), MIN_ANCHORS_PER_STOP)
        for n, k in enumerate(stops):
            if self.stop():
                raise KeyboardInterrupt
            name = rg.stop_id(tag, k)
            self.say(0.38 + 0.4 * n / len(stops),
                     f"topology: tag {tag} at stop {k + 1} ({n + 1} of {len(stops)})")
            self.sim.tag_to_stop(tag, k)
            t0 = time.monotonic()
            topo.begin_stop(name, t0)

            def stop_done(name=name, t0=t0) -> bool:
                if time.monotonic() - t0 < dwell + topo.settle_s:
                    return False
                status = rg.stop_statuses(topo.snapshot(), self.anchors, self.tags).get(name)
                return status is not None and status.anchors_with(opts.min_ranges_per_link) >= need

            st.run_until(stop_done, dwell + opts.timeout_s, self.stop)
            topo.end_stop(time.monotonic())
        ex = topo.snapshot()
        self.clocks(ex)
        s.stops = rg.stop_statuses(ex, self.anchors, self.tags)
        s.anchor_links = rg.anchor_links(ex, self.anchors, opts.min_ranges_per_link)
        _require(self.flow.check(PageId.TOPOLOGY, s), "topology discovery")
        self.ranges, self.sigma_one, nrows, dropped = rg.solve_input(
            ex, s.calibrations, self.shape, self.anchors, self.tags)
        moving = f"; {dropped} recorded while moving left out" if dropped else ""
        self.say(0.8, f"{nrows} ranges over {self.ranges.n_rows} links between "
                 f"{len(self.anchors)} anchors and {len(s.stops)} tag stops (one range scatters "
                 f"{self.sigma_one:.3f} m{moving}); solving")

    # --- 4. geometric alignment, 5. uncertainty, 6. export ------------------------------------
    def solve_and_export(self, renderer, reporter=None) -> None:
        s, opts, say = self.session, self.opts, self.say
        s.survey = self.check.status
        _require(self.flow.check(PageId.SURVEY, s), "survey")
        sigma = opts.sigma_uwb_m if opts.sigma_uwb_m is not None else self.sigma_one
        # acceptance gate: the survey against the ranges' own shape (app.workflow.accept)
        acc = accept.solve_and_accept(self.ranges, self.check.survey, sigma_uwb_m=sigma,
                                      progress=lambda f, t: say(0.8 + 0.1 * f, f"solve: {t}"),
                                      should_stop=self.stop, tag_height=opts.tag_height,
                                      device_offsets=opts.device_offsets)
        s.acceptance = self.report.acceptance = acc.acceptance
        res = acc.aligned
        for note in acc.acceptance.notes:
            say(-1, note)
        if res is None or (not res.success and not acc.acceptance.ok):
            raise QualityError(accept.summary(acc.acceptance))
        if not res.success:
            raise QualityError(f"the solve did not succeed: {res.message}")
        m = solver.heatmap(res, step_m=opts.heatmap_step_m)
        s.result = solver.status(res, True, m.worst_sigma3_m)
        self.report.result, self.report.map = res, m
        self.report.warnings += list(res.warnings)
        if acc.acceptance.ok:
            _require(self.flow.check(PageId.UNCERTAINTY, s), "localization uncertainty")
        say(0.92, f"solved: sigma_UWB {res.sigma_uwb_m:.3f} m, {s.result.outliers} outlier(s), "
            f"3-sigma {_nanmin(m.sigma3_m):.3f} .. {m.worst_sigma3_m:.3f} m over "
            f"{100 * m.covered:.0f} % of the floor")
        if opts.verify_path is not None:
            self.verify(res)
        files = exports.write_all(self.out, res, m, data=self.ranges, renderer=renderer,
                                  pairs=self.report.pairs, delays=self.report.delays,
                                  calibrations=s.calibrations,
                                  extra={"acceptance": acc.acceptance.to_dict()})
        if acc.acceptance.ok:  # a rejected survey is not the site's commissioning
            exports.save_to_store(self.store, self.site, res, self.check, s.devices,
                                  self.report.session_id)
        if self.report.verification is not None:
            files["verification"] = self.out / "verification.csv"
            verify.write_csv_file(files["verification"], self.report.verification)
        if reporter is not None:
            files["report"] = self.out / "report.pdf"
            reporter(files["report"], report.from_run(self, res, m, files.get("heatmap_png")))
        self.report.files = files
        s.exported = tuple(str(p) for p in files.values())
        say(1.0, f"{len(files)} files written to {self.out}")

    def verify(self, res) -> None:
        """The tag on every verification point, located with the anchors' prior (eq. 17)."""
        o = self.opts
        self.report.verification = verify.run_points(
            verify.read_points(o.verify_path), res, self.sim, self.station, self.session,
            self.anchors, self.tags[0], self.shape, self.sigma_one,
            dwell_s=o.stop_seconds / o.speed, timeout_s=o.timeout_s, say=self.say, stop=self.stop)

    def close(self) -> None:
        st = self.station
        if st is not None:
            st.close()
            self.report.lost = st.lost
            self.report.exchanges = st.recorder.exchanges
        if getattr(self, "writer", None) is not None:
            self.writer.close()
        if self.report.session_id is not None:
            self.store.end_session(self.report.session_id, received=self.report.exchanges,
                                   lost=self.report.lost, meta={"warnings": self.report.warnings[:50]})
        self.sim.close()


def _median(v) -> float:
    v = np.asarray(v, dtype=float)
    v = v[np.isfinite(v)]
    return float(np.median(v)) if v.size else math.nan


def _nanmin(v) -> float:
    v = np.asarray(v, dtype=float)
    v = v[np.isfinite(v)]
    return float(v.min()) if v.size else math.nan
