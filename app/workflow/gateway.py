"""Commissioning a real installation: radio-only devices, one gateway on the laptop's USB.

The steps of ``uwbc commission`` (app/workflow/commission.py) with what changes when the
anchors are mounted out of reach of a cable:

* connect: the devices on USB (the gateway: a listener, or an anchor put in monitor mode)
  are identified; every radio-only device goes through the bench (app/workflow/bench.py)
  while the others are still switched off in their boxes;
* device calibration: each hardware-delay pair stands on tripods with only its two devices
  switched on; the gateway's overheard Finals (or the report of the one device on USB)
  give the ranges (eq. 7 with the responder's clock factor, as accurate as eq. 2);
* topology: every device mounted and switched on, all ranges through the gateway; tag stops
  are assigned by when the device measured each range (app/link/devtime.py), so reports a
  gateway buffered while its cable was out land in the stop where they were measured, and
  the outage is reported.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace

import numpy as np

from app.errors import InputError, LinkError
from app.link import protocol as P
from app.workflow import devicecal as dc
from app.workflow.bench import run_bench
from app.workflow.collect import Collector, Exchanges
from app.workflow.procedural import ProceduralRun as _Run
from app.workflow.procedural import _median, _require
from app.core.flow import PageId
from app.workflow.station import Station, identify, remember_devices, statuses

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


class GatewayRun(_Run):
    """The commissioning of a site whose anchors and tag are radio-only (see module doc)."""

    def connect(self) -> None:
        s, opts, site = self.session, self.opts, self.site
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
        all_ids = idents + [b.identity for b in benched]
        s.devices = statuses(all_ids, None if opts.recalibrate else self.store)
        verdict = self.flow.check(PageId.CONNECT, s)
        _require(verdict, "the devices cannot be commissioned")
        self.report.warnings += list(verdict.warnings)
        remember_devices(self.store, all_ids)
        for d in s.devices:
            if d.port and not d.port.startswith("bench:"):
                self.say(-1, f"{d.id:<6} {d.role:<8} EUI {d.eui64}  {d.board}  {d.firmware}  USB")
        self.config = idents[0].info.config
        self.cfg_key = s.devices[0].uwb_config
        self.ranging = {d.id: d for d in s.devices if d.ranges}
        self.on_port = {i.id: i.port for i in idents}
        self.addr = {i.id: i.info.short_addr for i in all_ids}
        sid = self.store.begin_session(kind="commission", site=site.name,
                                       meta={"devices": {d.id: d.eui64 for d in s.devices},
                                             "gateway": [g.id for g in gateways],
                                             "simulated": True, "speed": opts.speed})
        self.report.session_id = sid
        self.writer = self.store.journal(sid)
        self.data = Collector(self.port_ids(), self.tags)
        self.outages = OutageLog()

        def on_link(dev: str, up: bool) -> None:
            s.set_connected(dev, up)
            o = self.outages.on_link(dev, up)
            self.say(-1, f"{dev}: link {'back' if up else 'lost; waiting for it to come back'}")
            if o is not None:
                self.say(-1, o.text(opts.speed))

        self.station = Station(dict(self.on_port), self.writer, self.data, on_link=on_link,
                               device_rate=opts.speed)
        self.outages.station = self.station
        self.station.start()
        for g in gateways:  # the Finals carry every range: report those (gateway mode)
            if g.role == "listener":
                self.station.client(g.id).set_monitor(P.Monitor.FINALS)
            else:
                self.station.client(g.id).set_monitor(P.Monitor.FINALS)
        self.gateways = [g.id for g in gateways]
        self.ranging_now = {d for d in self.ranging if d in self.on_port}

    def port_ids(self) -> list[str]:
        return list(self.on_port)

    def _bench_plug(self, dev: str) -> str:
        self.sim.request("power", id=dev, on=True)
        return self.sim.request("bench", id=dev, plug=True)["path"]

    def _bench_unplug(self, dev: str) -> None:
        self.sim.request("bench", id=dev, plug=False)
        self.sim.request("power", id=dev, on=False)

    def set_ranging(self, active: set[str]) -> None:
        """Only ``active`` devices range: the ones on USB by command, the radio-only ones
        switched on or off by the technician."""
        for dev in self.ranging:
            on = dev in active
            if on == (dev in self.ranging_now):
                continue
            if dev in self.on_port:
                c = self.station.client(dev)
                c.start_ranging() if on else c.stop_ranging()
            else:
                self.sim.request("power", id=dev, on=on)
        self.ranging_now = set(active)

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
                     f"device calibration: pair {k + 1}/{len(pairs)}: {b} placed {distance:g} m from "
                     f"{a}, only these two switched on")
            self.set_ranging({a, b})
            self.sim.place_pair(a, b, distance)
            if k == 0:
                self._check_gateway_hears(a, b)
            since = time.monotonic() + self.data.settle_s
            true_m = self.sim.laser(a, b)
            done = st.run_until(lambda: dc.pair_count(with_relayed(self.data.snapshot()), a, b, since,
                                                      true_m) >= opts.pair_exchanges,
                                opts.timeout_s, self.stop)
            rec = dc.pair_recording(with_relayed(self.data.snapshot()), a, b, true_m, since)
            self.sim.mount(b)
            if not done and rec.n < 5:
                raise LinkError(f"pair {a}-{b}: only {rec.n} exchanges in {opts.timeout_s:g} s "
                                f"reached the laptop; is the gateway ({', '.join(self.gateways)}) "
                                "within radio range of both, and both switched on?")
            ok, msg = dc.regime_message(rec, self.config.prf_mhz)
            if not ok:
                self.report.warnings.append(msg)
            self.say(-1, f"{a}-{b}: laser {true_m:.3f} m, {rec.n} exchanges, median "
                     f"{_median(rec.measured_m):.3f} m at {_median(rec.rssi_dbm):.1f} dBm")
            recs.append(rec)
        self.say(0.36, "every device mounted at its place and switched on")
        self.set_ranging(set(self.ranging))
        result = dc.estimate(recs, self.shape, {d: v[0] for d, v in known.items()}) if recs else None
        if result is not None:
            self.report.warnings += list(result.warnings)
        self.report.delays, self.report.pairs = result, recs
        s.calibrations = dc.calibrations(s.devices, result, known, {}, "")
        _require(self.flow.check(PageId.DEVICE_CAL, s), "device calibration")
        n = dc.save(store, s.devices, s.calibrations, {}, clock_kind="", clock_reference="",
                    site=self.site.name, session=self.report.session_id)
        for c in s.calibrations.values():
            self.say(-1, f"{c.id:<6} hw delay {c.delay_ns:+.3f} +- {c.std_ns:.3f} ns ({c.source})")
        self.say(0.37, f"device calibration stored in the database ({n} records)")

    def solve_and_export(self, renderer, reporter=None) -> None:
        super().solve_and_export(renderer, reporter)
        self.write_over_air()

    def write_over_air(self) -> None:
        """Every radio-only device gets its position (anchors) and calibration record through
        the gateway, read back and compared; one line per device, failures named."""
        from app.workflow.ota import Target, write_devices

        res, s = self.report.result, self.session
        pos = {d: tuple(float(v) for v in res.positions_m[k]) for k, d in enumerate(res.ids)
               if res.roles[k] == "anchor"}
        targets = []
        for d in s.devices:
            if d.id in self.on_port or not d.ranges or d.id not in self.addr:
                continue
            cal = s.calibrations.get(d.id)
            rec = (dc.device_record(cal, self.config.channel, self.config.prf_mhz, self.shape)
                   if cal is not None and cal.delay_ns is not None else None)
            targets.append(Target(d.id, self.addr[d.id], pos.get(d.id), rec))
        gw = self.gateways[0]
        reader = next(r for r in self.station.recorder.readers if r.name == self.on_port[gw])
        self.say(0.97, f"writing positions and calibrations over the air through {gw} into "
                 f"{len(targets)} device(s)")
        results = write_devices(reader, targets, gateway=gw, say=lambda w: self.say(-1, w.text()))
        self.report.over_air = results
        failed = [w for w in results if not w.ok]
        for w in failed:
            self.report.warnings.append(f"over the air: {w.message}; write it again when the device "
                                        "is reachable (or plug it in)")
        path = self.out / "over_air.csv"
        from app.core.tables import write_csv

        write_csv(path, ["device", "ok", "rounds", "retries", "message"],
                  ([w.id, int(w.ok), w.rounds, w.retries, w.message] for w in results))
        self.report.files["over_air"] = path
        self.say(0.99, f"over the air: {len(results) - len(failed)} of {len(results)} device(s) "
                 "hold their position and calibration (read back equal)"
                 + (f"; FAILED: {', '.join(w.id for w in failed)}" if failed else ""))

    def relayed(self) -> int:
        """Ranges the gateways relayed so far."""
        st = self.station.recorder.state
        return sum(st[self.on_port[g]].overheard for g in self.gateways)

    def _check_gateway_hears(self, a: str, b: str, device_s: float = HEAR_WITHIN_S) -> None:
        """One clear message, early, when the gateway hears nobody."""
        n0 = self.relayed()
        heard = self.station.run_until(lambda: self.relayed() > n0, device_s / self.opts.speed, self.stop)
        if not heard:
            gw = ", ".join(self.gateways)
            raise LinkError(f"{gw} hears no ranging device: nothing relayed over the air in "
                            f"{device_s:g} s with {a} and {b} switched on; put the gateway within "
                            f"radio range of the anchors (and check it uses the site's UWB "
                            f"configuration {self.cfg_key}), then start again")

    def clocks(self, ex) -> None:
        super().clocks(with_relayed(ex))
        self.outages.settle()
        for o in self.outages.outages:
            self.report.warnings.append(o.text(self.opts.speed))
