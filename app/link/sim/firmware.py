"""The simulated firmware of one device: identity, memory, commands, the event buffer.

Events get their sequence number when the firmware creates them. They wait in a bounded
buffer (the USB CDC buffer) until the port can take them; when the buffer is full the
newest event is dropped and counted. Every event that gets a sequence number but never
reaches the host is logged with its cause, so tests can compare the host's gap count with
exactly what the simulator dropped.
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass, field

from app.core.ranging.constants import DEFAULT_ANTENNA_DELAY_TICKS
from app.core.site.layout import DeviceSpec, UwbConfig
from app.link import protocol as P

log = logging.getLogger(__name__)

#: Events the device buffers while its port cannot take them (a listener reports about
#: 1500 events/s in a 10-device hall: this is about 10 s of its output).
BUFFER_EVENTS = 16384
#: Replies remembered by token, so a retried command is answered, not executed again.
REPLY_CACHE = 16


@dataclass
class DropLog:
    """Events that got a sequence number but never reached the host, by cause."""

    overflow: list = field(default_factory=list)
    in_transit: list = field(default_factory=list)
    corrupted: list = field(default_factory=list)
    reboot: list = field(default_factory=list)
    no_host: int = 0

    def as_dict(self) -> dict:
        return {"overflow": len(self.overflow), "in_transit": len(self.in_transit),
                "corrupted": len(self.corrupted), "reboot": len(self.reboot),
                "total": self.total, "no_host": self.no_host}

    @property
    def total(self) -> int:
        """Events lost while a host session was active (the host sees these as gaps)."""
        return len(self.overflow) + len(self.in_transit) + len(self.corrupted) + len(self.reboot)

    def seqs(self) -> list:
        """(boot_count, seq) of every lost event, sorted."""
        return sorted(self.overflow + self.in_transit + self.corrupted + self.reboot)


class SimFirmware:
    """State and command handling of one simulated device."""

    def __init__(self, spec: DeviceSpec, config: UwbConfig) -> None:
        self.spec = spec
        self.index = -1
        # "Flash": survives reboots.
        self.label = spec.id
        self.calibration: dict[tuple[int, int], P.CalibrationRecord] = {}
        self.config = config
        self.role = P.Role.from_site(spec.role)
        self.monitor = P.Monitor.ALL if self.role == P.Role.LISTENER else P.Monitor.OFF
        self.antenna_delay = (DEFAULT_ANTENNA_DELAY_TICKS, DEFAULT_ANTENNA_DELAY_TICKS)
        self.boot_count = 0
        self.buffer_limit = BUFFER_EVENTS
        self.drops = DropLog()
        self.generated = 0
        # RAM: reset at boot.
        self.boot_t = 0.0
        self.online = True
        self.ranging = True
        self.seq = 0
        self.outbox: deque = deque()
        self.labels: dict[int, str] = {}
        self.neighbours: dict[int, float] = {}
        self.peer_ppm: dict[int, float] = {}
        self.poll_cursor = 0
        self.slot_counter = 0
        self.exchanges = 0
        self.overflow_count = 0
        self.buffering = False  # a host session is active: keep events for it
        self._replies: dict[int, P.Message] = {}
        self.reboot_at: float | None = None
        self.identify_until = float("-inf")
        self.identify_count = 0
        self.position_mm: tuple[int, int, int] | None = None  # flash
        self.bench = False  # plugged in at the bench (a radio-only device on a USB port for now)
        self.powered = True

    # --- identity ----------------------------------------------------------------------
    @property
    def has_port(self) -> bool:
        """True while the device has a USB port (its events can reach a host)."""
        return self.spec.usb or self.bench

    def identifying(self, now: float) -> bool:
        """True while the LEDs blink and the buzzer beeps (Identify)."""
        return now < self.identify_until

    @property
    def short_addr(self) -> int:
        return self.spec.short_addr

    def label_of(self, addr: int) -> str:
        """What this device calls ``addr``: the learnt label, else the short address in hex."""
        if addr == self.short_addr:
            return self.label
        return self.labels.get(addr) or f"{addr:04X}"

    def info(self, token: int, now: float) -> P.Info:
        s = self.spec
        return P.Info(token, s.eui64, s.short_addr, self.label, s.board, s.antenna, s.firmware, self.role,
                      self.config, self.ranging, self.antenna_delay[0], self.antenna_delay[1],
                      int((now - self.boot_t) * 1000) & 0xFFFFFFFF, self.boot_count)

    # --- life cycle --------------------------------------------------------------------
    def boot(self, now: float, reason: int) -> None:
        """Power-up or reboot: RAM cleared, sequence restarts at 0 with a Boot event."""
        for seq, _frame in self.outbox:
            self.drops.reboot.append((self.boot_count, seq))
        self.outbox.clear()
        self.boot_count += 1
        self.boot_t = now
        self.online = True
        self.ranging = True
        self.seq = 0
        self.labels = {}
        self.neighbours = {}
        self.peer_ppm = {}
        self.poll_cursor = 0
        self.exchanges = 0
        self.overflow_count = 0
        # The acknowledged reboot's token survives (retained RAM), so a retry sent because
        # its acknowledgement was lost does not reboot the device a second time.
        self._replies = {k: v for k, v in self._replies.items() if v[0] is P.Reboot}
        self.reboot_at = None
        self.emit(lambda seq: P.Boot(seq, self.spec.eui64, self.short_addr, self.label,
                                     self.boot_count, reason))

    # --- events ------------------------------------------------------------------------
    def emit(self, build) -> None:
        """Create an event (``build(seq)``) and queue its frame for the port."""
        seq = self.seq
        self.seq = (self.seq + 1) & 0xFFFFFFFF
        self.generated += 1
        if not self.has_port:
            return
        if not self.buffering:
            self.drops.no_host += 1
            return
        if len(self.outbox) >= self.buffer_limit:
            self.overflow_count += 1
            self.drops.overflow.append((self.boot_count, seq))
            return
        self.outbox.append((seq, build(seq).encode()))

    def heartbeat(self, now: float) -> None:
        self.emit(lambda seq: P.Heartbeat(seq, int((now - self.boot_t) * 1000) & 0xFFFFFFFF,
                                          min(len(self.outbox), 0xFFFF), self.overflow_count,
                                          self.exchanges, self.ranging))

    # --- commands ----------------------------------------------------------------------
    def new_host_session(self) -> None:
        """The host closed the port: the next host numbers its commands afresh, so the
        replies kept for retries of this host's tokens must not answer the next one's."""
        self._replies.clear()

    def handle(self, msg: P.Message, now: float) -> P.Message | None:
        """Execute a host command and return its reply (a retry gets the cached reply)."""
        token = getattr(msg, "token", None)
        if token is None:
            return None  # events from a host make no sense; ignore
        cached = self._replies.get(token)
        if cached is not None and cached[0] == type(msg):
            return cached[1]
        reply = self._execute(msg, token, now)
        self._replies[token] = (type(msg), reply)
        if len(self._replies) > REPLY_CACHE:
            self._replies.pop(next(iter(self._replies)))
        return reply

    def _execute(self, msg: P.Message, token: int, now: float) -> P.Message:
        ok = P.Ack(token, int(msg.TYPE), P.Status.OK)
        if isinstance(msg, P.GetInfo):
            return self.info(token, now)
        if isinstance(msg, P.SetConfig):
            try:
                msg.config.validate()
            except ValueError:
                return P.Ack(token, int(msg.TYPE), P.Status.BAD_ARGUMENT)
            self.config = msg.config
            return ok
        if isinstance(msg, P.SetRole):
            self.role = msg.role
            return ok
        if isinstance(msg, P.StartRanging):
            self.ranging = True
            return ok
        if isinstance(msg, P.StopRanging):
            self.ranging = False
            return ok
        if isinstance(msg, P.GetAntennaDelay):
            return P.AntennaDelay(token, *self.antenna_delay)
        if isinstance(msg, P.SetAntennaDelay):
            self.antenna_delay = (msg.tx_ticks, msg.rx_ticks)
            return ok
        if isinstance(msg, P.WriteCalibration):
            r = msg.record
            self.calibration[(r.channel, r.prf_mhz)] = r
            return ok
        if isinstance(msg, P.ReadCalibration):
            rec = self.calibration.get((msg.channel, msg.prf_mhz))
            return P.Calibration(token, P.Status.OK if rec else P.Status.NOT_FOUND, rec)
        if isinstance(msg, P.SetLabel):
            if not msg.label:
                return P.Ack(token, int(msg.TYPE), P.Status.BAD_ARGUMENT)
            self.label = msg.label
            return ok
        if isinstance(msg, P.Reboot):
            self.reboot_at = now + 0.2
            return ok
        if isinstance(msg, P.SetMonitor):
            self.monitor = msg.level
            return ok
        if isinstance(msg, P.WritePosition):
            self.position_mm = (msg.x_mm, msg.y_mm, msg.z_mm)
            return ok
        if isinstance(msg, P.ReadPosition):
            if self.position_mm is None:
                return P.Position(token, P.Status.NOT_FOUND, 0, 0, 0)
            return P.Position(token, P.Status.OK, *self.position_mm)
        if isinstance(msg, P.Identify):
            self.identify_until = now + msg.seconds
            self.identify_count += 1
            return ok
        return P.Ack(token, int(msg.TYPE), P.Status.UNSUPPORTED)
