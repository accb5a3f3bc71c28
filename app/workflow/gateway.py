"""Commissioning a real installation: radio-only devices, one gateway on the laptop's USB.

The steps of ``uwbc commission`` (app/workflow/commission.py) with what changes when the
anchors are mounted out of reach of a cable:

* connect: the devices on USB (the gateway: a listener, or an anchor put in monitor mode)
  are identified; every radio-only device goes through the bench (app/workflow/bench.py)
  while the others are still switched off in their boxes;
* device calibration: each hardware-delay pair stands on tripods with only its two devices
  switched on; the gateway's overheard Finals (or the report of the one device on USB)
  give the ranges (eq. 7 with the responder's clock factor, as accurate as eq. 2);
  :class:`GatewayStation` is the step controllers' station: it switches the radio-only
  devices on and off through the technician's hands, and its collector counts the relayed
  clock-corrected ranges;
* topology: every device mounted and switched on, all ranges through the gateway; tag stops
  are assigned by when the device measured each range (app/link/devtime.py), so reports a
  gateway buffered while its cable was out land in the stop where they were measured, and
  the outage is reported.

The steps are the same step controllers (app.workflow.steps) as for a site on USB; only the
station and the connect step differ.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace

import numpy as np

from app.core.site.flow import PageId
from app.errors import InputError, LinkError
from app.link import protocol as P
from app.workflow import devicecal as dc
from app.workflow.bench import run_bench
from app.workflow.collect import Collector, Exchanges
from app.workflow.commission import _require, _Run
from app.workflow.station import Station, identify
from app.workflow.steps import ConnectStep

log = logging.getLogger(__name__)

#: The gateway must relay a range within this long of the first pair switched on [device s].
HEAR_WITHIN_S = 6.0


def with_relayed(ex: Exchanges) -> Exchanges:
    """The exchanges with every clock-corrected SS-TWR range (eq. 7: the initiator's own or a
    gateway's relayed report that carries the responder's clock factor) counted with the
    DS-TWR ones, for the pair recordings and the clock offsets."""
    return replace(ex, ds=ex.ds | np.isfinite(ex.ppm))


def radio_only(site) -> list[str]:
    """Ranging devices (anchors, tags) the site has without a USB port."""
    return [d.id for d in site.devices if not d.usb and d.role in ("anchor", "tag")]


@dataclass
class Outage:
    """A gateway's link was down from ``lost_s`` to ``back_s`` [host monotonic s]."""

    device: str
    lost_s: float
    back_s: float | None = None
    lost_events_before: int = 0
    lost_events: int | None = None

    def text(self, speed: float = 1.0) -> str:
        if self.back_s is None:
            return f"{self.device}: link lost, not back yet"
        lost = "" if self.lost_events is None else (
            "; nothing lost (the device buffered its reports)" if self.lost_events == 0
            else f"; {self.lost_events} reports lost")
        return (f"{self.device}: link was down {speed * (self.back_s - self.lost_s):.1f} s (device "
                f"time); its buffered reports are placed where they were measured{lost}")


@dataclass
class OutageLog:
    """Link losses of the station's ports (call ``on_link``); reported per interval."""

    station: Station | None = None
    outages: list[Outage] = field(default_factory=list)

    def on_link(self, dev: str, up: bool, now: float | None = None) -> Outage | None:
        now = time.monotonic() if now is None else now
        lost = self.station.lost if self.station is not None else 0
        if not up:
            self.outages.append(Outage(dev, now, lost_events_before=lost))
            return None
        for o in reversed(self.outages):
            if o.device == dev and o.back_s is None:
                o.back_s = now
                return o
        return None

    def settle(self) -> None:
        """Count what each finished outage lost (sequence gaps seen since it began)."""
        if self.station is None:
            return
        for o in self.outages:
            if o.back_s is not None and o.lost_events is None:
                o.lost_events = self.station.lost - o.lost_events_before


class RelayedCollector(Collector):
    """A collector whose snapshots count the relayed clock-corrected ranges (:func:`with_relayed`)."""

    _relayed: tuple | None = None

    def snapshot(self) -> Exchanges:
        base = super().snapshot()
        cached = self._relayed
        if cached is None or cached[0] is not base:
            cached = self._relayed = (base, with_relayed(base))
        return cached[1]


class GatewayStation(Station):
    """The station of a gateway site: records from the USB ports (the gateway among them);
    the radio-only devices are switched on and off by the technician (``power(id, on)``).

    The first time a pair is switched on, the gateway must relay a range within
    :data:`HEAR_WITHIN_S` device seconds, or one clear LinkError says so.
    """

    def __init__(self, ports, journal, collector, *, ranging: list[str], power,
                 gateways: list[str], speed: float = 1.0, should_stop=None, **kw) -> None:
        super().__init__(ports, journal, collector, **kw)
        self.radio = [d for d in ranging if d not in self.ports]
        self.ranging_usb = [d for d in ranging if d in self.ports]
        self._usb_on = set(self.ranging_usb)
        self.power = power
        self.gateways = list(gateways)
        self.speed = float(speed)
        self.should_stop = should_stop
        self._radio_on: set[str] = set()  # still in their boxes
        self.heard_checked = False
        self.config_key = ""

    def set_ranging(self, active) -> None:
        want = set(self.ranging_usb) | set(self.radio) if active is None else set(active)
        for dev in self.ranging_usb:  # a listener on USB never ranges: not commanded
            on = dev in want
            if on != (dev in self._usb_on):
                c = self.client(dev)
                c.start_ranging() if on else c.stop_ranging()
        self._usb_on = want & set(self.ranging_usb)
        for dev in self.radio:
            on = dev in want
            if on != (dev in self._radio_on):
                self.power(dev, on)
        self._radio_on = want & set(self.radio)
        if active is not None and len(want) == 2 and not self.heard_checked:
            self.heard_checked = True
            self._check_gateway_hears(*sorted(want))

    def new_phase(self) -> Collector:
        old = self.collector
        self.set_collector(RelayedCollector(old.usb, old.tags, settle_s=old.settle_s))
        return self.collector

    def write_calibration(self, device_id: str, record) -> None:
        if device_id in self.ports:
            super().write_calibration(device_id, record)
        # a radio-only device gets its record over the air after the solve

    def relayed(self) -> int:
        """Ranges the gateways relayed so far."""
        st = self.recorder.state
        return sum(st[self.ports[g]].overheard for g in self.gateways)

    def _check_gateway_hears(self, a: str, b: str, device_s: float = HEAR_WITHIN_S) -> None:
        """One clear message, early, when the gateway hears nobody."""
        n0 = self.relayed()
        if not self.run_until(lambda: self.relayed() > n0, device_s / self.speed, self.should_stop):
            if self.should_stop is not None and self.should_stop():
                raise KeyboardInterrupt
            gw = ", ".join(self.gateways)
            raise LinkError(f"{gw} hears no ranging device: nothing relayed over the air in "
                            f"{device_s:g} s with {a} and {b} switched on; put the gateway within "
                            f"radio range of the anchors (and check it uses the site's UWB "
                            f"configuration {self.config_key}), then start again")


class GatewayRun(_Run):
    """The commissioning of a site whose anchors and tag are radio-only (see module doc)."""

    def connect(self) -> None:
        s, opts, site, prog = self.session, self.opts, self.site, self.progress
        if prog.resumed:
            self.say(0.0, f"resuming the commissioning of {site.name} in {self.out} "
                     f"({prog.summary()}); --restart starts again")
        self.say(0.0, f"starting the simulated site {site.name} (speed {opts.speed:g}x)")
        ports = self.sim.start()
        radio = radio_only(site)
        for dev in radio:  # still in their boxes
            self.sim.request("power", id=dev, on=False)
        self.say(0.01, f"identifying {len(ports)} USB device(s)")
        idents = identify(list(ports.values()))
        gateways = [i for i in idents if i.role == "listener"]
        if not gateways:
            gateways = [i for i in idents if i.role == "anchor"][:1]
        if not gateways:
            raise InputError("no gateway: plug a listener (or one anchor) into the laptop; it "
                             "relays what the radio-only devices measure")
        self.say(0.02, f"bench: {len(radio)} radio-only device(s), plugged in one at a time")
        benched = run_bench(
            [(d, site.device(d).role) for d in radio], site.uwb,
            plug=self._bench_plug, unplug=self._bench_unplug,
            store=None if opts.recalibrate else self.store, say=lambda t: self.say(-1, t))
        self.ctx = ctx = self.new_context()
        step = ConnectStep(ctx, order=[d.id for d in site.devices])
        step.start(0.0)
        step.identified(idents + [b.identity for b in benched], use_database=not opts.recalibrate)
        if not step.same_devices_as_before():
            self.say(0.02, "other devices answer than when the run began: starting again")
            self.progress = ctx.progress = self.fresh_progress()
            step.identified([], use_database=not opts.recalibrate)
        ok = step.accept()
        for m in step.take_messages():
            if m.level == "warning":
                self.report.warnings.append(m.text)
        _require(self.flow.check(PageId.CONNECT, s), "the devices cannot be commissioned")
        assert ok
        for d in s.devices:
            if d.port and not d.port.startswith("bench:"):
                self.say(-1, f"{d.id:<6} {d.role:<8} EUI {d.eui64}  {d.board}  {d.firmware}  USB")
        self.on_port = {i.id: i.port for i in idents}
        self.addr = {i.id: i.info.short_addr for i in idents + [b.identity for b in benched]}
        self.gateways = [g.id for g in gateways]
        self.begin_session({"gateway": self.gateways})
        self.outages = OutageLog()

        def on_link(dev: str, up: bool) -> None:
            s.set_connected(dev, up)
            o = self.outages.on_link(dev, up)
            self.say(-1, f"{dev}: link {'back' if up else 'lost; waiting for it to come back'}")
            if o is not None:
                self.say(-1, o.text(opts.speed))

        self.station = GatewayStation(
            dict(self.on_port), self.writer, RelayedCollector(self.port_ids(), ctx.tags),
            ranging=[d.id for d in s.devices if d.ranges],
            power=lambda dev, on: self.sim.request("power", id=dev, on=on),
            gateways=self.gateways, speed=opts.speed, should_stop=self.stop,
            on_link=on_link, device_rate=opts.speed)
        self.station.config_key = ctx.uwb_config
        self.outages.station = self.station
        self.station.start()
        for g in self.gateways:  # the Finals carry every range: report those (gateway mode)
            self.station.client(g).set_monitor(P.Monitor.FINALS)
        # the devices on USB other than the gateway range until the first pair is set up
        ctx.station = self.station

    def port_ids(self) -> list[str]:
        return list(self.on_port)

    def _bench_plug(self, dev: str) -> str:
        self.sim.request("power", id=dev, on=True)
        return self.sim.request("bench", id=dev, plug=True)["path"]

    def _bench_unplug(self, dev: str) -> None:
        self.sim.request("bench", id=dev, plug=False)
        self.sim.request("power", id=dev, on=False)

    def calibrate(self) -> None:
        super().calibrate()
        self.say(0.37, "every device mounted at its place and switched on")

    def topology(self) -> None:
        super().topology()
        self.outages.settle()
        for o in self.outages.outages:
            self.report.warnings.append(o.text(self.opts.speed))

    def solve_and_export(self, renderer, reporter=None) -> None:
        super().solve_and_export(renderer, reporter)
        if self.report.acceptance is None or self.report.acceptance.ok:
            self.write_over_air()

    def write_over_air(self) -> None:
        """Every radio-only device gets its position (anchors) and calibration record through
        the gateway, read back and compared; one line per device, failures named."""
        from app.workflow.ota import write_devices

        ctx = self.ctx
        targets = over_air_targets(self.report.result, self.session, self.addr, set(self.on_port),
                                   ctx.radio, ctx.bias_shape())
        gw = self.gateways[0]
        reader = next(r for r in self.station.recorder.readers if r.name == self.on_port[gw])
        self.say(0.97, f"writing positions and calibrations over the air through {gw} into "
                 f"{len(targets)} device(s)")
        results = write_devices(reader, targets, gateway=gw, say=lambda w: self.say(-1, w.text()))
        self.report.over_air = results
        for w in results:
            if not w.ok:
                self.report.warnings.append(f"over the air: {w.message}; write it again when the "
                                            "device is reachable (or plug it in)")
        path = self.out / "over_air.csv"
        write_over_air_csv(path, results)
        self.report.files["over_air"] = path
        self.say(0.99, over_air_summary(results)[0])


def over_air_targets(result, session, short_addr: dict, on_port: set, radio, shape) -> list:
    """What each radio-only ranging device should hold: its solved position (anchors) and
    its calibration record (app.workflow.ota.Target), in the session's order."""
    from app.workflow.ota import Target

    pos = {d: tuple(float(v) for v in result.positions_m[k]) for k, d in enumerate(result.ids)
           if result.roles[k] == "anchor"}
    targets = []
    for d in session.devices:
        if d.id in on_port or not d.ranges or d.id not in short_addr:
            continue
        cal = session.calibrations.get(d.id)
        rec = (dc.device_record(cal, radio.channel, radio.prf_mhz, shape)
               if cal is not None and cal.delay_ns is not None and radio is not None else None)
        targets.append(Target(d.id, short_addr[d.id], pos.get(d.id), rec))
    return targets


def write_over_air_csv(path, results) -> None:
    """over_air.csv: device, ok, rounds, retries, message (one row per device written)."""
    from app.core.files.tables import write_csv

    write_csv(path, ["device", "ok", "rounds", "retries", "message"],
              ([w.id, int(w.ok), w.rounds, w.retries, w.message] for w in results))


def over_air_summary(results) -> tuple[str, list[str]]:
    """The line for the technician, and the devices that failed."""
    failed = [w.id for w in results if not w.ok]
    return (f"over the air: {len(results) - len(failed)} of {len(results)} device(s) hold their "
            "position and calibration (read back equal)"
            + (f"; FAILED: {', '.join(failed)}" if failed else ""), failed)
