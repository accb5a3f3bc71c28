"""What the wizard's pages share: the session, the links, the data, the background work.

:class:`Commissioning` lives in the GUI thread. It owns the simulator (when simulating),
the :class:`app.gui.workers.LinkHub`, the background runners and the calibration database,
and keeps the :class:`app.core.site.flow.Session` the flow rules read. Exchanges from the link
workers go into the current phase's :class:`app.workflow.collect.Collector`; pages read
snapshots of it from their timers, never once per message.

It is also the step controllers' station (:class:`app.workflow.steps.StationPort`:
``set_ranging``, ``new_phase``, ``write_calibration``) and holds their
:class:`app.workflow.steps.StepContext` (``steps``), with the run's resume record once the
welcome page has chosen between resuming a run and a new one (:meth:`begin_run`).
"""

from __future__ import annotations

import logging
from pathlib import Path

from PySide6.QtCore import QObject, Signal

from app.core.site.flow import Flow, Session
from app.core.site.layout import Site, load_site
from app.gui.background import BackgroundRunner
from app.gui.workers import LinkHub
from app.workflow import devicecal as dc
from app.workflow.collect import Collector
from app.workflow.gateway import RelayedCollector, radio_only

#: How well a tripod holds the tag at its height [m] (the wizard's "tag on a tripod").
TRIPOD_STD_M = 0.02
from app.workflow.simsite import SimulatedSite
from app.workflow.station import config_key
from app.workflow.steps import (ConnectStep, RunProgress, SolveOutcome, StepContext, StepOptions,
                                apply_clocks, known_delays, solve_task, take_outcome)
from app.workflow.steps.writer import DeferredWriter

__all__ = ["Commissioning", "SolveOutcome", "solve_task"]

#: Messages kept for the pages' message line and the resume summary.
MESSAGES_KEPT = 200

log = logging.getLogger(__name__)


class Commissioning(QObject):
    """The wizard's shared state and services (see module docstring)."""

    devices_changed = Signal()
    link_changed = Signal(str, bool)
    status_message = Signal(str)
    failed = Signal(str)
    calibration_changed = Signal()
    result_changed = Signal(bool)  # surveyed
    simulator_ready = Signal()
    #: The positions and calibrations written over the air (a gateway site), after the export.
    over_air_done = Signal()

    def __init__(self, site_path: str | None, store, parent=None, *, speed: float = 1.0,
                 stop_seconds: float = 3.0) -> None:
        super().__init__(parent)
        self.site_path = Path(site_path) if site_path else None
        self.site: Site | None = load_site(site_path) if site_path else None
        self.simulated = self.site is not None
        self.store = store
        self.flow = Flow()
        self.session = Session(site=self.site.name if self.site else "", simulated=self.simulated)
        self.speed = speed
        #: How long the tag stays at a stop [device seconds].
        self.stop_seconds = stop_seconds
        self.sim: SimulatedSite | None = None
        self.hub = LinkHub(self)
        # device seconds per host second: the simulation's speed (its clock is the host's
        # times the speed), 1 for real devices; the same as ``uwbc commission``
        self.hub.device_rate = speed if site_path else 1.0
        #: Radio-only devices of a simulated gateway site: identified at the bench, then heard
        #: through the gateway (a listener, or one anchor, on USB) that records in gateway mode.
        self.radio_only: list[str] = radio_only(self.site) if self.site is not None else []
        if self.radio_only:
            self.hub.record_roles = ("anchor", "tag", "listener")
        self.hub.over_air_finished.connect(self._over_air_finished)
        #: Over-the-air writes (app.workflow.ota.DeviceWrite) once done; None before.
        self.over_air: list | None = None
        self.over_air_pending = False
        self.hub.identified.connect(self._on_identified)
        self.hub.exchanges_received.connect(self._on_batch)
        self.hub.link_lost.connect(lambda d: self._on_link(d, False))
        self.hub.link_restored.connect(lambda d: self._on_link(d, True))
        self.hub.failed.connect(self._on_port_failed)
        self.hub.command_finished.connect(self._on_command)
        self.hands = BackgroundRunner(self, replace=False, name="technician")
        self.solver = BackgroundRunner(self, replace=True, name="solve")
        self.fitter = BackgroundRunner(self, replace=True, name="fit")
        self.identities: dict[str, object] = {}
        self.asked_ports: set[str] = set()
        self.failed_ports: dict[str, str] = {}
        self.collector = Collector((), ())
        self.session_id: int | None = None
        #: Verification points measured on the verify page (app.workflow.verify.PointCheck).
        self.verification: list | None = None
        #: A placed floor plan (app.core.site.floorplan.FloorPlan) and its image, for the report.
        self.floor_plan = None
        self.floor_plan_path: str | None = None
        self.topology: SolveOutcome | None = None
        self.aligned: SolveOutcome | None = None
        self.export_dir: Path | None = None
        self.closed = False
        self._ranging_on: dict[str, bool] = {}
        self.batches = 0
        #: (level, text) of everything said to the technician, newest last.
        self.messages: list[tuple[str, str]] = []
        self.progress: RunProgress | None = None
        dwell_s = stop_seconds / (speed if self.simulated else 1.0)
        #: Database writes of the steps, off the GUI thread and in order.
        self.writer = DeferredWriter()
        self.steps = StepContext(session=self.session, flow=self.flow, store=store, station=self,
                                 defer=self.writer,
                                 options=StepOptions(pair_exchanges=dc.PAIR_EXCHANGES,
                                                     stop_dwell_s=dwell_s, timeout_s=60.0),
                                 avoid=({frozenset((n.a, n.b)) for n in self.site.nlos}
                                        if self.site is not None else set()))
        self.connect_step = ConnectStep(self.steps, order=[d.id for d in self.site.devices]
                                        if self.site is not None else None)

    # --- what the steps produced (kept in their context) -------------------------------------
    @property
    def pairs(self) -> list:
        return self.steps.pairs

    @property
    def delays(self):
        return self.steps.delays

    @property
    def survey_check(self):
        return self.steps.survey

    @survey_check.setter
    def survey_check(self, check) -> None:
        self.steps.survey = check

    # --- the run and its messages ------------------------------------------------------------
    def open_runs(self) -> list:
        """Unfinished wizard runs of this site (newest first) the welcome page offers."""
        return [r for r in self.store.open_runs("wizard") if r.site == self.session.site]

    def begin_run(self, resume: bool) -> RunProgress:
        """Resume the newest unfinished run of this site, or begin a new one."""
        if self.progress is None:
            self.progress = RunProgress.open(self.store, "wizard", self.session.site, "",
                                             fresh=not resume, defer=self.writer)
            self.steps.progress = self.progress
            if self.progress.resumed:
                self.say("info", f"resuming the run of {self.session.site or 'this site'}: "
                         f"{self.progress.summary()}")
        return self.progress

    @property
    def unsaved(self) -> bool:
        """Something was recorded or measured and the result is not exported yet."""
        s = self.session
        return bool(s.devices) and not s.exported and (
            bool(self.pairs) or bool(s.stops) or any(c.source == "measured"
                                                     for c in s.calibrations.values()))

    def say(self, level: str, text: str) -> None:
        """A line for the technician: kept, logged and shown on the page's message line."""
        self.messages.append((level, text))
        del self.messages[:-MESSAGES_KEPT]
        (log.warning if level in ("warning", "error") else log.info)("%s", text)
        prefix = {"warning": "Note: ", "error": "Problem: ", "question": "Check: "}.get(level, "")
        self.status_message.emit(prefix + text)

    def show_write_errors(self) -> None:
        """Database writes that failed in the background, said on the page (the timers call it)."""
        for text in self.writer.take_errors():
            self.say("error", f"the calibration database refused a write: {text}")

    def _on_command(self, device: str, what: str, ok: bool, message: str) -> None:
        if not ok:
            self.say("error", f"{device}: {what} failed: {message}")
        elif what == "write calibration":
            self.say("info", f"{device}: calibration written into the device's memory")

    # --- devices ---------------------------------------------------------------------------
    @property
    def anchors(self) -> list[str]:
        return self.steps.anchors

    @property
    def tags(self) -> list[str]:
        return self.steps.tags

    @property
    def ranging(self) -> list[str]:
        return self.steps.ranging

    def start_simulator(self) -> None:
        """Start the simulated site in the background; ``simulator_ready`` when its ports are up.

        A gateway site's radio-only devices go through the bench first, one at a time (the
        simulated technician plugs each in, it is identified and labelled, and unplugged)."""
        if self.sim is not None or self.site is None:
            return
        self.sim = SimulatedSite(self.site, speed=self.speed, site_path=self.site_path)
        run = self.hands.start(self._start_site)

        def done(run_id, value):
            if run_id != run:
                return
            _ports, benched, lines = value
            for line in lines:
                self.say("info", line)
            for b in benched:
                self.identities[b.identity.port] = b.identity
                self._ranging_on[b.identity.id] = False  # back in its box until needed
            # the USB ports are asked first: with only the benched devices known, the connect
            # page would count as complete before the gateway has answered
            self.simulator_ready.emit()
            if benched:
                self._on_identified_many([b.identity for b in benched])

        self.hands.finished.connect(done)

    def _start_site(self):
        """(ports, benched devices, bench lines): in the technician's thread."""
        from app.workflow.bench import run_bench

        ports = self.sim.start()
        if not self.radio_only:
            return ports, [], []
        for dev in self.radio_only:  # still in their boxes
            self.sim.request("power", id=dev, on=False)
        lines: list[str] = [f"bench: {len(self.radio_only)} radio-only device(s), plugged in one "
                            "at a time"]
        site = self.site

        def plug(dev: str) -> str:
            self.sim.request("power", id=dev, on=True)
            return self.sim.request("bench", id=dev, plug=True)["path"]

        def unplug(dev: str) -> None:
            self.sim.request("bench", id=dev, plug=False)
            self.sim.request("power", id=dev, on=False)

        benched = run_bench([(d, site.device(d).role) for d in self.radio_only], site.uwb,
                            plug=plug, unplug=unplug, store=None, say=lines.append)
        return ports, benched, lines

    def connect_ports(self, ports) -> None:
        """Identify (and record from) every port, in one worker each."""
        if self.session_id is None:
            self.session_id = self.store.begin_session(
                kind="wizard", site=self.session.site or None,
                meta={"simulated": self.simulated, "ports": list(ports),
                      "run": self.progress.run_id if self.progress is not None else None})
            self.steps.store_session = self.session_id
        self.asked_ports |= set(ports)
        self.hub.open(list(ports), self.store, self.session_id)

    @property
    def pending_ports(self) -> set[str]:
        """Ports asked to identify that have neither answered nor failed yet."""
        done = {i.port for i in self.identities.values()} | set(self.failed_ports)
        return self.asked_ports - done

    def _on_port_failed(self, port: str, message: str) -> None:
        self.failed_ports[port] = message
        self.failed.emit(message)

    def _on_identified(self, ident) -> None:
        self.identities[ident.port] = ident  # by port: two devices may share a label
        self._on_identified_many([ident])
        if self.radio_only and ident.id in self.gateways():
            self.hub.set_monitor(ident.id)

    def _on_identified_many(self, idents) -> None:
        try:
            self.connect_step.identified(list(idents))
        except Exception as exc:  # noqa: BLE001 - the database refusing is shown, not fatal here
            self.failed.emit(str(exc))
        self.collector = self._new_collector()
        self.devices_changed.emit()

    def gateways(self) -> list[str]:
        """Devices on USB that relay the radio-only ones: the listeners, else the first anchor."""
        on_usb = [i for i in self.identities.values() if not i.port.startswith("bench:")]
        found = [i.id for i in on_usb if i.role == "listener"]
        return found or [i.id for i in on_usb if i.role == "anchor"][:1]

    def port_ids(self) -> list[str]:
        """Devices whose own reports arrive on a port of this laptop."""
        return [d.id for d in self.session.devices if not d.port.startswith("bench:")]

    def _new_collector(self) -> Collector:
        if self.radio_only:
            return RelayedCollector(self.port_ids(), self.tags)
        return Collector([d.id for d in self.session.devices], self.tags)

    def _on_batch(self, batch) -> None:
        self.batches += 1
        self.collector.add(batch.rows, t0=batch.t0)

    def _on_link(self, device: str, up: bool) -> None:
        self.session.set_connected(device, up)
        self.link_changed.emit(device, up)
        what = ("back; recording carries on" if up else
                "lost: check the USB cable; the wizard carries on when it is back")
        self.say("info" if up else "warning", f"{device}: link {what}")

    def set_ranging(self, active) -> None:
        """Only ``active`` devices range (a pair on the bench); None: every device."""
        want = set(self.ranging) if active is None else set(active)
        switch = []
        for dev in self.ranging:
            on = dev in want
            if self._ranging_on.get(dev, True) != on:
                if self.hub.on_port(dev):
                    self.hub.set_ranging(dev, on)
                else:
                    switch.append((dev, on))
                self._ranging_on[dev] = on
        if switch and self.sim is not None:
            # radio-only devices: the technician switches them, off the GUI thread, in turn
            self.hands.start(self._power, switch)

    def _power(self, switch) -> None:
        for dev, on in switch:
            self.sim.request("power", id=dev, on=on)

    def new_phase(self) -> Collector:
        """Start collecting afresh (the devices were moved: calibration is over)."""
        self.collector = self._new_collector()
        return self.collector

    def write_calibration(self, device_id: str, record) -> None:
        """Queue a calibration record to the device's link worker (``command_finished``); a
        radio-only device gets it over the air after the export (:meth:`write_over_air`)."""
        if self.hub.on_port(device_id):
            self.hub.write_calibration(device_id, record)

    # --- over the air (a gateway site) -----------------------------------------------------
    def write_over_air(self, out_dir) -> bool:
        """Every radio-only device's position and calibration through the gateway, read back;
        ``over_air_done`` when finished (over_air.csv in ``out_dir``). False: nothing to do."""
        from app.workflow.gateway import over_air_targets

        gws = [g for g in self.gateways() if self.hub.on_port(g)]
        out = self.aligned
        if not self.radio_only or not gws or out is None or self.over_air_pending:
            return False
        addr = {i.id: i.info.short_addr for i in self.identities.values()}
        targets = over_air_targets(out.result, self.session, addr, set(self.port_ids()),
                                   self.radio_config, self.bias_shape())
        self.over_air_dir = Path(out_dir)
        self.over_air_pending = True
        self.say("info", f"writing positions and calibrations over the air through {gws[0]} into "
                 f"{len(targets)} device(s)")
        self.hub.write_over_air(gws[0], targets)
        return True

    def _over_air_finished(self, gateway: str, results) -> None:
        from app.workflow.gateway import over_air_summary, write_over_air_csv

        self.over_air_pending = False
        self.over_air = list(results)
        for w in results:
            self.say("info" if w.ok else "warning", f"over the air: {w.text()}")
        try:
            write_over_air_csv(self.over_air_dir / "over_air.csv", results)
        except Exception as exc:  # noqa: BLE001 - shown; the devices hold what they hold
            self.say("error", f"over_air.csv not written: {exc}")
        text, failed = over_air_summary(results)
        self.say("warning" if failed else "info", text)
        self.over_air_done.emit()

    @property
    def uwb_config(self) -> str:
        return self.steps.uwb_config

    @property
    def radio_config(self):
        ident = next(iter(self.identities.values()), None)
        return ident.info.config if ident is not None else None

    def bias_shape(self):
        return self.steps.bias_shape()

    def known_delays(self) -> dict[str, tuple[float, float]]:
        """Devices the database knows for this configuration: {id: (delay, std)}."""
        return known_delays(self.steps)

    # --- solving ---------------------------------------------------------------------------
    def solve(self, surveyed: bool) -> int:
        """Solve in the background from what was collected (a new run replaces the old)."""
        survey = self.survey_check.survey if (surveyed and self.survey_check) else None
        opts = self.steps.options
        return self.solver.start(solve_task, self.collector.snapshot(), dict(self.session.calibrations),
                                 self.bias_shape(), self.anchors, self.tags, survey,
                                 sigma_uwb_m=opts.sigma_uwb_m, heatmap_step_m=opts.heatmap_step_m,
                                 tag_height=opts.tag_height if survey is not None else None,
                                 device_offsets=opts.device_offsets, progress=True)

    def set_tag_height(self, height_m: float | None, std_m: float = TRIPOD_STD_M) -> None:
        """The tag rides on a tripod at ``height_m`` in the survey's frame (None: it does not);
        the next solve with the survey uses it (the same option as ``--tag-height``)."""
        from dataclasses import replace

        value = None if height_m is None else (float(height_m), float(std_m))
        self.steps.options = replace(self.steps.options, tag_height=value)

    def take_outcome(self, out: SolveOutcome) -> None:
        """A finished solve: keep it and tell the flow."""
        take_outcome(self.session, out)
        if out.surveyed:
            self.aligned = out
            self.steps.solve = out
        else:
            self.topology = out
        self.result_changed.emit(out.surveyed)

    def set_clock(self, clocks: dict, reference: str, kind: str) -> None:
        apply_clocks(self.session, clocks, reference, kind)
        self.calibration_changed.emit()

    # --- shutdown --------------------------------------------------------------------------
    def threads(self) -> list:
        return (self.hub.threads() + self.hands.threads() + self.solver.threads()
                + self.fitter.threads())

    def shutdown(self) -> None:
        """Stop everything this wizard started: background work, links, simulator, database."""
        if self.closed:
            return
        self.closed = True
        for r in (self.solver, self.fitter, self.hands):
            r.shutdown()
        self.hub.shutdown()
        if self.sim is not None:
            self.sim.close()
        self.writer.close()  # every recorded pair and stop is in the database before it closes
        if self.session_id is not None:
            try:
                self.store.end_session(self.session_id, received=len(self.collector))
            except Exception:  # noqa: BLE001 - closing must finish
                log.exception("could not end the session")
        self.store.close()

    def config_key_of(self, info) -> str:
        return config_key(info.config)
