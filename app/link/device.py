"""Command client for one device: acknowledgements, timeouts and retries.

A command is sent with a fresh token and retried with the *same* token when no reply comes
in time; the firmware remembers its last replies by token, so a retried command is never
executed twice (a reboot is not repeated because its acknowledgement was lost).
"""

from __future__ import annotations

import logging
import random
import threading

from app.core.site.layout import UwbConfig
from app.errors import LinkError
from app.link import protocol as P
from app.link.reader import PortReader

log = logging.getLogger(__name__)


#: Tokens are unique in this process over every client and port, from a random start: a
#: device remembers its last replies by token, and a command of a new client (or of the next
#: program to open the port) must never be answered with the reply to an older one.
_TOKENS = {"next": random.SystemRandom().randrange(1, 0x10000)}
_TOKENS_LOCK = threading.Lock()


def next_token() -> int:
    """A fresh 16-bit command token (1 ... 65535)."""
    with _TOKENS_LOCK:
        t = _TOKENS["next"]
        _TOKENS["next"] = t % 0xFFFF + 1
        return t


class DeviceClient:
    """Commands to the device behind one :class:`PortReader`.

    Parameters
    ----------
    reader : the started reader of the device's port.
    timeout_s : wait for one reply [s].
    retries : further attempts after the first.
    """

    def __init__(self, reader: PortReader, *, timeout_s: float = 0.5, retries: int = 3) -> None:
        self.reader = reader
        self.timeout_s = timeout_s
        self.retries = retries
        self._token = 0
        self._lock = threading.Lock()
        self.retried = 0

    def _next_token(self) -> int:
        self._token = next_token()
        return self._token

    def command(self, build, what: str) -> P.Message:
        """Send ``build(token)`` until a reply arrives; LinkError after the last retry."""
        token = self._next_token()
        msg = build(token)
        last = "no reply"
        for attempt in range(self.retries + 1):
            if attempt:
                self.retried += 1
                log.debug("%s: %s: retry %d", self.reader.name, what, attempt)
            try:
                reply = self.reader.request(msg, self.timeout_s)
            except LinkError as exc:
                last = str(exc)
                if not self.reader.wait_connected(self.timeout_s):
                    continue
                continue
            if reply is not None:
                if isinstance(reply, P.Ack) and reply.status != P.Status.OK:
                    raise LinkError(f"{self.reader.name}: the device refused '{what}' "
                                    f"({reply.status.name.lower().replace('_', ' ')})")
                return reply
        raise LinkError(f"{self.reader.name}: no answer to '{what}' after {self.retries + 1} "
                        f"attempts ({last})")

    def _ack(self, build, what: str) -> None:
        reply = self.command(build, what)
        if not isinstance(reply, P.Ack):
            raise LinkError(f"{self.reader.name}: unexpected reply to '{what}': {type(reply).__name__}")

    def get_info(self) -> P.Info:
        """Identity, configuration and state of the device."""
        reply = self.command(P.GetInfo, "get info")
        if not isinstance(reply, P.Info):
            raise LinkError(f"{self.reader.name}: unexpected reply to 'get info': {type(reply).__name__}")
        return reply

    def set_config(self, config: UwbConfig) -> None:
        """Set channel, PRF, preamble, data rate and TX power."""
        config.validate("config")
        self._ack(lambda t: P.SetConfig(t, config), "set configuration")

    def set_role(self, role: P.Role) -> None:
        """Make the device a talker, listener or tag."""
        self._ack(lambda t: P.SetRole(t, P.Role(role)), "set role")

    def set_label(self, label: str) -> None:
        """Store the device's name (the site id, e.g. "A1"); other devices learn it over the air."""
        self._ack(lambda t: P.SetLabel(t, label), "set label")

    def start_ranging(self) -> None:
        """Start AURA ranging."""
        self._ack(P.StartRanging, "start ranging")

    def stop_ranging(self) -> None:
        """Stop AURA ranging (the device keeps listening)."""
        self._ack(P.StopRanging, "stop ranging")

    def get_antenna_delay(self) -> tuple[int, int]:
        """(tx_ticks, rx_ticks) antenna delay registers."""
        reply = self.command(P.GetAntennaDelay, "get antenna delay")
        if not isinstance(reply, P.AntennaDelay):
            raise LinkError(f"{self.reader.name}: unexpected reply to 'get antenna delay'")
        return reply.tx_ticks, reply.rx_ticks

    def set_antenna_delay(self, tx_ticks: int, rx_ticks: int) -> None:
        """Write the antenna delay registers [ticks]."""
        for v in (tx_ticks, rx_ticks):
            if not 0 <= int(v) <= 0xFFFF:
                raise ValueError(f"antenna delay {v} ticks does not fit the 16-bit register")
        self._ack(lambda t: P.SetAntennaDelay(t, int(tx_ticks), int(rx_ticks)), "set antenna delay")

    def write_calibration(self, record: P.CalibrationRecord) -> None:
        """Store calibration coefficients in the device's memory."""
        self._ack(lambda t: P.WriteCalibration(t, record), "write calibration")

    def read_calibration(self, channel: int, prf_mhz: int) -> P.CalibrationRecord | None:
        """The stored coefficients for a configuration, or None when none are stored."""
        reply = self.command(lambda t: P.ReadCalibration(t, channel, prf_mhz), "read calibration")
        if not isinstance(reply, P.Calibration):
            raise LinkError(f"{self.reader.name}: unexpected reply to 'read calibration'")
        return reply.record if reply.status == P.Status.OK else None

    def reboot(self) -> None:
        """Reboot the device (acknowledged before it restarts)."""
        self._ack(P.Reboot, "reboot")

    def set_monitor(self, level: P.Monitor) -> None:
        """What the device reports of the traffic it overhears (protocol version 2): an anchor
        with ``Monitor.FINALS`` becomes a gateway for the radio-only devices around it."""
        self._ack(lambda t: P.SetMonitor(t, P.Monitor(level)), "set monitor")

    def identify(self, seconds: int = 5) -> None:
        """Blink the LEDs and beep for ``seconds`` (protocol version 2), so the technician
        finds which box this is; 0 stops."""
        if not 0 <= int(seconds) <= 255:
            raise ValueError(f"identify for {seconds} s: expected 0 ... 255")
        self._ack(lambda t: P.Identify(t, int(seconds)), "identify")
