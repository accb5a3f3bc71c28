"""Commands to a radio-only device through a gateway (protocol version 2, ``Relay``).

A relayed command is one ``Relay`` to the gateway, retried with the same token until its
``RelayReply`` comes back (the gateway re-sends it over the air each time and answers a
repeated token from memory once it has the reply); the inner command keeps one token too,
so the target executes it once however often it is retried. Over the air a command or its
reply can be lost, so relayed commands get more attempts than commands on a cable.
"""

from __future__ import annotations

import random

from app.errors import LinkError
from app.link import protocol as P
from app.link.device import DeviceClient

#: Attempts of one relayed command (the first and the retries): with 20 % loss each way a
#: try gets through with probability 0.64; ten tries all fail once in 30 000.
ATTEMPTS = 10
#: Wait for one relayed reply [s]: two legs over the air and a busy AURA schedule.
TIMEOUT_S = 1.0


def relay_client(reader, *, timeout_s: float = TIMEOUT_S, attempts: int = ATTEMPTS) -> DeviceClient:
    """The gateway's client for relayed commands: one per gateway, shared by every target
    (the gateway remembers relayed replies by token, so tokens must not repeat across
    targets; DeviceClient's tokens are unique in the process from a random start)."""
    return DeviceClient(reader, timeout_s=timeout_s, retries=attempts - 1)


class RelayedDevice:
    """Commands to the device ``name`` (short address ``target_addr``) through a gateway.

    ``client`` is the gateway's :func:`relay_client`; ``gateway`` its label (for messages).
    """

    def __init__(self, client: DeviceClient, target_addr: int, name: str,
                 gateway: str = "the gateway") -> None:
        self.client = client
        self.target_addr = int(target_addr)
        self.name = name
        self.gateway = gateway
        self.attempts = client.retries + 1
        self._retried0 = client.retried
        # Inner tokens start at random: the target remembers its last replies by token, and
        # a token of an earlier session (the bench) must not be answered from that memory.
        self._token = random.randrange(1, 0xFFFF)

    def _inner_token(self) -> int:
        self._token = self._token % 0xFFFF + 1
        return self._token

    @property
    def retried(self) -> int:
        """Retries of this device's commands so far."""
        return self.client.retried - self._retried0

    def command(self, inner: P.Message, what: str) -> P.Message:
        """The target's reply to ``inner``; LinkError naming the device when none came back."""
        try:
            reply = self.client.command(lambda t: P.Relay(t, self.target_addr, inner), what)
        except LinkError as exc:
            if "refused" in str(exc):
                raise
            raise LinkError(f"{self.name}: no answer through {self.gateway} to '{what}' after "
                            f"{self.attempts} attempts (out of radio range, switched off, or "
                            "firmware without relayed commands)") from None
        if not isinstance(reply, P.RelayReply) or reply.target_addr != self.target_addr:
            raise LinkError(f"{self.name}: unexpected reply to '{what}' through {self.gateway}")
        inner_reply = reply.reply
        if isinstance(inner_reply, P.Ack) and inner_reply.status != P.Status.OK:
            raise LinkError(f"{self.name}: the device refused '{what}' "
                            f"({inner_reply.status.name.lower().replace('_', ' ')})")
        return inner_reply

    def write_position(self, position_m) -> tuple[int, int, int]:
        """Store the device's position; returns what was sent [mm]."""
        mm = tuple(int(round(float(v) * 1000.0)) for v in position_m)
        self.command(P.WritePosition(self._inner_token(), *mm), "write position")
        return mm

    def read_position(self) -> tuple[int, int, int] | None:
        reply = self.command(P.ReadPosition(self._inner_token()), "read position")
        if not isinstance(reply, P.Position):
            raise LinkError(f"{self.name}: unexpected reply to 'read position'")
        return (reply.x_mm, reply.y_mm, reply.z_mm) if reply.status == P.Status.OK else None

    def write_calibration(self, record: P.CalibrationRecord) -> None:
        self.command(P.WriteCalibration(self._inner_token(), record), "write calibration")

    def read_calibration(self, channel: int, prf_mhz: int) -> P.CalibrationRecord | None:
        reply = self.command(P.ReadCalibration(self._inner_token(), channel, prf_mhz), "read calibration")
        if not isinstance(reply, P.Calibration):
            raise LinkError(f"{self.name}: unexpected reply to 'read calibration'")
        return reply.record if reply.status == P.Status.OK else None
