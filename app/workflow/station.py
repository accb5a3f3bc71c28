"""The laptop's side of the devices: who is on which port, and recording from them.

``identify`` asks every port who is there (GetInfo over the real serial stack) and turns the
answers into :class:`app.core.site.flow.DeviceStatus` values, with what the calibration database
already knows. :class:`Station` records from the ranging devices' ports: every batch goes
into the session journal (the recorder's job: nothing received is lost when a cable is
pulled) and the exchanges into a :class:`app.workflow.collect.Collector`.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Callable, Mapping

from app.core.site.flow import DeviceStatus
from app.errors import LinkError
from app.link import protocol as P
from app.link.device import DeviceClient
from app.link.recorder import Recorder
from app.link.transport import SerialLink
from app.workflow.collect import Collector

log = logging.getLogger(__name__)

ROLE_NAMES = {P.Role.TALKER: "anchor", P.Role.LISTENER: "listener", P.Role.TAG: "tag"}


def config_key(cfg) -> str:
    """The store's key of a UWB configuration (``ch5-prf64-p128-6800kbps``)."""
    return cfg.key


@dataclass(frozen=True)
class Identity:
    """A port and the device that answered on it."""

    port: str
    info: P.Info

    @property
    def id(self) -> str:
        return self.info.label or f"{self.info.short_addr:04X}"

    @property
    def role(self) -> str:
        return ROLE_NAMES.get(P.Role(self.info.role), "anchor")


#: Commands wait this long for a reply, and are retried this often: a busy laptop (or a
#: simulator sharing its processor) may answer late, and a retried command is never
#: executed twice (docs/protocol.md).
COMMAND_TIMEOUT_S = 1.0
COMMAND_RETRIES = 5


def client(reader) -> DeviceClient:
    """A command client with the commissioning's patience."""
    return DeviceClient(reader, timeout_s=COMMAND_TIMEOUT_S, retries=COMMAND_RETRIES)


def _ask_all(rec: Recorder) -> dict[str, P.Info]:
    infos = {}
    for r in rec.readers:
        info = client(r).get_info()
        rec.state[r.name].info = info
        infos[r.name] = info
    return infos


def identify(ports: list[str], link_factory=SerialLink) -> list[Identity]:
    """Open every port, ask the device who it is, close again (LinkError naming the port)."""
    rec = Recorder(ports, None, link_factory=link_factory)
    try:
        rec.open(identify=False)
        infos = _ask_all(rec)
    finally:
        rec.close()
    return [Identity(p, infos[p]) for p in rec.ports]


def statuses(identities: list[Identity], store=None) -> tuple[DeviceStatus, ...]:
    """DeviceStatus of each identified device; ``known_delay`` from the database."""
    out = []
    for ident in identities:
        info = ident.info
        key = config_key(info.config)
        known = False
        if store is not None:
            known = store.current_calibration(info.eui64, key).hw_delay is not None
        out.append(DeviceStatus(id=ident.id, role=ident.role, usb=True, eui64=info.eui64,
                                port=ident.port, firmware=info.firmware, board=info.board,
                                uwb_config=key, connected=True, known_delay=known))
    return tuple(out)


def remember_devices(store, identities: list[Identity]) -> None:
    """Add or update every identified device in the calibration database."""
    for ident in identities:
        info = ident.info
        cfg = info.config
        store.upsert_device(info.eui64, short_id=ident.id, role=ident.role, board=info.board,
                            antenna=info.antenna, firmware=info.firmware, label=info.label,
                            uwb_config={"channel": cfg.channel, "prf_mhz": cfg.prf_mhz,
                                        "preamble": cfg.preamble,
                                        "data_rate_kbps": cfg.data_rate_kbps})


class Station:
    """Records from some ports into a journal and a collector, on the caller's thread.

    It is the step controllers' :class:`app.workflow.steps.base.StationPort` for devices on
    USB: :meth:`set_ranging`, :meth:`new_phase`, :meth:`write_calibration`.

    Parameters
    ----------
    ports : {device id: port path} of the devices to record from.
    journal : the session's JournalWriter (or None: nothing journaled).
    collector : receives every exchange.
    on_link : called with (device id, connected) when a link is lost or comes back.
    device_rate : device seconds per host second (1 for real devices, a simulation's speed;
        None: estimated from the heartbeats): the collector places each exchange when its
        device measured it.
    """

    def __init__(self, ports: Mapping[str, str], journal, collector: Collector, *,
                 on_link: Callable[[str, bool], None] | None = None,
                 link_factory=SerialLink, device_rate: float | None = 1.0) -> None:
        self.ports = dict(ports)
        self._by_port = {p: d for d, p in self.ports.items()}
        self.collector = collector
        self._rows: list[dict] = []
        self.recorder = Recorder(list(self.ports.values()), journal, link_factory=link_factory,
                                 sink=self._rows.append, window_s=0.0, device_rate=device_rate)
        self.on_link = on_link
        self._connected = {d: True for d in self.ports}
        self._ranging = set(self.ports)
        self.started = False

    def start(self) -> None:
        """Open the ports (LinkError naming the first that fails)."""
        self.recorder.open(identify=False)
        self.started = True
        try:
            _ask_all(self.recorder)
        except LinkError:
            self.close()
            raise

    def set_collector(self, collector: Collector) -> None:
        """Send the exchanges to another collector from now on (a new phase)."""
        self.pump(0.0)
        self.collector = collector

    def pump(self, timeout: float = 0.05) -> int:
        """Journal one batch, pass its exchanges on, report link changes; rows received."""
        n = self.recorder.poll(timeout)
        if self._rows:
            rows, self._rows[:] = list(self._rows), []
            self.collector.add(rows, t0=self.recorder.t0)
        for port, st in self.recorder.state.items():
            dev = self._by_port[port]
            if st.connected != self._connected[dev]:
                self._connected[dev] = st.connected
                log.info("%s: link %s", dev, "back" if st.connected else "lost")
                if self.on_link is not None:
                    self.on_link(dev, st.connected)
        return n

    def run_until(self, done: Callable[[], bool], timeout_s: float,
                  should_stop: Callable[[], bool] | None = None,
                  tick: Callable[[], None] | None = None) -> bool:
        """Pump until ``done()``; False when ``timeout_s`` passed or should_stop() said so."""
        deadline = time.monotonic() + timeout_s
        last_tick = 0.0
        while not done():
            if time.monotonic() > deadline or (should_stop is not None and should_stop()):
                return False
            self.pump(0.05)
            if tick is not None and time.monotonic() - last_tick > 1.0:
                last_tick = time.monotonic()
                tick()
        return True

    def wait(self, seconds: float) -> None:
        """Pump for ``seconds`` (host time)."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.pump(min(0.05, max(0.0, end - time.monotonic())))

    # --- the StationPort of the step controllers -------------------------------------------
    def set_ranging(self, active) -> None:
        """Only ``active`` devices range (a pair on the bench); None: every device."""
        want = set(self.ports) if active is None else set(active)
        for dev in self.ports:
            on = dev in want
            if on != (dev in self._ranging):
                c = self.client(dev)
                c.start_ranging() if on else c.stop_ranging()
        self._ranging = want & set(self.ports)

    def new_phase(self) -> Collector:
        """Collect afresh from now on (the devices were moved); the new collector."""
        old = self.collector
        self.set_collector(Collector(old.usb, old.tags, settle_s=old.settle_s))
        return self.collector

    def write_calibration(self, device_id: str, record) -> None:
        """Store a calibration record in the device's memory (LinkError when it refuses)."""
        self.client(device_id).write_calibration(record)

    def connected(self, device_id: str) -> bool:
        return self._connected.get(device_id, False)

    def client(self, device_id: str) -> DeviceClient:
        """Command client of a device on one of the station's ports."""
        port = self.ports[device_id]
        for r in self.recorder.readers:
            if r.name == port:
                return client(r)
        raise LinkError(f"{device_id}: not recorded by this station")

    def backlog(self, device_id: str) -> int | None:
        """Events the device still had to deliver at its last heartbeat (None: none seen):
        after a replug, a gateway's buffered reports are all in once this is small again."""
        return self.recorder.state[self.ports[device_id]].backlog

    def catch_up(self, device_id: str, timeout_s: float, below: int = 50) -> bool:
        """Pump until the device is connected and its backlog is below ``below`` events."""
        return self.run_until(lambda: self.connected(device_id) and (self.backlog(device_id) or 0) < below,
                              timeout_s)

    @property
    def lost(self) -> int:
        return self.recorder.lost

    def close(self) -> None:
        """Journal what was received, close the ports."""
        if self.started:
            self.recorder.close()
            if self._rows:
                rows, self._rows[:] = list(self._rows), []
                self.collector.add(rows, t0=self.recorder.t0)
            self.started = False
