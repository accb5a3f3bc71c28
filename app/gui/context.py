"""What the wizard's pages share: the session, the links, the data, the background work.

:class:`Commissioning` lives in the GUI thread. It owns the simulator (when simulating),
the :class:`app.gui.workers.LinkHub`, the background runners and the calibration database,
and keeps the :class:`app.core.flow.Session` the flow rules read. Exchanges from the link
workers go into the current phase's :class:`app.workflow.collect.Collector`; pages read
snapshots of it from their timers, never once per message.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, replace
from pathlib import Path

from PySide6.QtCore import QObject, Signal

from app.core.flow import Flow, Session
from app.core.site import Site, load_site
from app.gui.background import BackgroundRunner
from app.gui.workers import LinkHub
from app.workflow import ranges as rg
from app.errors import QualityError
from app.workflow import accept, solver
from app.workflow.collect import Collector
from app.workflow.simsite import SimulatedSite
from app.workflow.station import config_key, remember_devices, statuses

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class SolveOutcome:
    """One background solve: its input, result, map (aligned solves) and pair residuals."""

    surveyed: bool
    data: object
    result: object
    map: object
    residuals: dict
    sigma_one_m: float
    rows: int
    dropped: int
    seconds: float
    #: The survey judged against the ranges (aligned solves; app.core.acceptance).
    acceptance: object = None


def solve_task(ex, cals, shape, anchors, tags, survey, *, progress=None, should_stop=None) -> SolveOutcome:
    """Ranges from the snapshot, the solve, and (with a survey) the heatmap; off the GUI thread."""
    t0 = time.monotonic()
    data, sigma, rows, dropped = rg.solve_input(ex, cals, shape, anchors, tags)
    verdict = None
    if survey is None:
        res = solver.solve(data, None, sigma_uwb_m=sigma, progress=progress, should_stop=should_stop)
    else:
        acc = accept.solve_and_accept(data, survey, sigma_uwb_m=sigma, progress=progress,
                                      should_stop=should_stop)
        if acc.aligned is None:
            raise QualityError(accept.summary(acc.acceptance))
        res, verdict = acc.aligned, acc.acceptance
    m = solver.heatmap(res) if (survey is not None and res.success) else None
    return SolveOutcome(survey is not None, data, res, m, solver.residuals(res, data), sigma, rows,
                        dropped, time.monotonic() - t0, verdict)


class Commissioning(QObject):
    """The wizard's shared state and services (see module docstring)."""

    devices_changed = Signal()
    link_changed = Signal(str, bool)
    status_message = Signal(str)
    failed = Signal(str)
    calibration_changed = Signal()
    result_changed = Signal(bool)  # surveyed
    simulator_ready = Signal()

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
        self.hub.device_rate = speed if site_path else 1.0  # simulated devices run at this speed
        self.hub.identified.connect(self._on_identified)
        self.hub.exchanges_received.connect(self._on_batch)
        self.hub.link_lost.connect(lambda d: self._on_link(d, False))
        self.hub.link_restored.connect(lambda d: self._on_link(d, True))
        self.hub.failed.connect(self._on_port_failed)
        self.hands = BackgroundRunner(self, replace=False, name="technician")
        self.solver = BackgroundRunner(self, replace=True, name="solve")
        self.fitter = BackgroundRunner(self, replace=True, name="fit")
        self.identities: dict[str, object] = {}
        self.asked_ports: set[str] = set()
        self.failed_ports: dict[str, str] = {}
        self.collector = Collector((), ())
        self.session_id: int | None = None
        self.shape = None
        self.pairs: list = []
        self.delays = None
        self.survey_check = None
        #: Verification points measured on the verify page (app.workflow.verify.PointCheck).
        self.verification: list | None = None
        #: A placed floor plan (app.core.floorplan.FloorPlan) and its image, for the report.
        self.floor_plan = None
        self.floor_plan_path: str | None = None
        self.topology: SolveOutcome | None = None
        self.aligned: SolveOutcome | None = None
        self.export_dir: Path | None = None
        self.closed = False
        self._ranging_on: dict[str, bool] = {}
        self.batches = 0

    # --- devices ---------------------------------------------------------------------------
    @property
    def anchors(self) -> list[str]:
        return [d.id for d in self.session.devices if d.role == "anchor"]

    @property
    def tags(self) -> list[str]:
        return [d.id for d in self.session.devices if d.role == "tag"]

    @property
    def ranging(self) -> list[str]:
        return [d.id for d in self.session.devices if d.ranges and d.usb]

    def start_simulator(self) -> None:
        """Start the simulated site in the background; ``simulator_ready`` when its ports are up."""
        if self.sim is not None or self.site is None:
            return
        self.sim = SimulatedSite(self.site, speed=self.speed, site_path=self.site_path)
        run = self.hands.start(self.sim.start)

        def done(run_id, ports):
            if run_id == run:
                self.simulator_ready.emit()

        self.hands.finished.connect(done)

    def connect_ports(self, ports) -> None:
        """Identify (and record from) every port, in one worker each."""
        if self.session_id is None:
            self.session_id = self.store.begin_session(
                kind="wizard", site=self.session.site or None,
                meta={"simulated": self.simulated, "ports": list(ports)})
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
        self.identities[ident.id] = ident
        try:
            remember_devices(self.store, [ident])
        except Exception as exc:  # noqa: BLE001 - the database refusing is shown, not fatal here
            self.failed.emit(str(exc))
        order = {d.id: k for k, d in enumerate(self.site.devices)} if self.site else {}
        idents = sorted(self.identities.values(), key=lambda i: (order.get(i.id, 999), i.id))
        self.session.devices = statuses(idents, self.store)
        self.collector = Collector([d.id for d in self.session.devices], self.tags)
        self.devices_changed.emit()

    def _on_batch(self, batch) -> None:
        self.batches += 1
        self.collector.add(batch.rows, t0=batch.t0)

    def _on_link(self, device: str, up: bool) -> None:
        self.session.set_connected(device, up)
        self.link_changed.emit(device, up)
        what = ("back; recording carries on" if up else
                "lost: check the USB cable; the wizard carries on when it is back")
        self.status_message.emit(f"{device}: link {what}")

    def set_ranging(self, active) -> None:
        """Only ``active`` devices range (a pair on the bench); None: every device."""
        want = set(self.ranging) if active is None else set(active)
        for dev in self.ranging:
            on = dev in want
            if self._ranging_on.get(dev, True) != on:
                self.hub.set_ranging(dev, on)
                self._ranging_on[dev] = on

    def new_phase(self) -> Collector:
        """Start collecting afresh (the devices were moved: calibration is over)."""
        self.collector = Collector([d.id for d in self.session.devices], self.tags)
        return self.collector

    @property
    def uwb_config(self) -> str:
        return self.session.devices[0].uwb_config if self.session.devices else ""

    @property
    def radio_config(self):
        ident = next(iter(self.identities.values()), None)
        return ident.info.config if ident is not None else None

    def bias_shape(self):
        if self.shape is None:
            self.shape = self.store.default_bias(self.uwb_config)
        return self.shape

    def known_delays(self) -> dict[str, tuple[float, float]]:
        """Devices the database knows for this configuration: {id: (delay, std)}."""
        out = {}
        for d in self.session.devices:
            if d.ranges and d.usb and d.known_delay:
                cal = self.store.current_calibration(d.eui64, self.uwb_config).hw_delay
                if cal is not None:
                    out[d.id] = (cal.delay_ns, cal.std_ns if cal.std_ns is not None else float("nan"))
        return out

    # --- solving ---------------------------------------------------------------------------
    def solve(self, surveyed: bool) -> int:
        """Solve in the background from what was collected (a new run replaces the old)."""
        survey = self.survey_check.survey if (surveyed and self.survey_check) else None
        return self.solver.start(solve_task, self.collector.snapshot(), dict(self.session.calibrations),
                                 self.bias_shape(), self.anchors, self.tags, survey, progress=True)

    def take_outcome(self, out: SolveOutcome) -> None:
        """A finished solve: keep it and tell the flow."""
        status = solver.status(out.result, out.surveyed,
                               out.map.worst_sigma3_m if out.map is not None else float("nan"))
        if out.surveyed:
            self.aligned = out
            self.session.acceptance = out.acceptance
            self.session.result = status
        else:
            self.topology = out
            self.session.topology = status
        self.result_changed.emit(out.surveyed)

    def set_clock(self, clocks: dict, reference: str, kind: str) -> None:
        s = self.session
        s.calibrations = {k: replace(c, clock_ppm=clocks[k].clock_ppm if k in clocks else
                                     (0.0 if k == reference else c.clock_ppm), clock_kind=kind)
                          for k, c in s.calibrations.items()}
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
        if self.session_id is not None:
            try:
                self.store.end_session(self.session_id, received=len(self.collector))
            except Exception:  # noqa: BLE001 - closing must finish
                log.exception("could not end the session")
        self.store.close()

    def config_key_of(self, info) -> str:
        return config_key(info.config)
