"""Protocol version 2: commands relayed over the air by a gateway, and the device's position.

* ``Relay`` (command 0x0E) asks the gateway to send one command over the air to the device
  with short address ``target_addr``; the gateway answers with ``RelayReply`` (0x44, same
  token) carrying the target's reply once it came back over the air. Nothing comes back when
  the command or its reply is lost on the air: the host retries with the same token (the
  gateway answers a repeated token from its memory once it has the reply), and the inner
  command keeps its own token, so the target never executes a retried command twice.
* ``WritePosition`` (0x0F) / ``ReadPosition`` (0x10) / ``Position`` (0x45): the device's own
  position in millimetres, kept in non-volatile memory (downlink-TDoA tags need the anchors
  to know where they are).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from app.errors import ProtocolError
from app.link.wire import _REGISTRY, Message, MsgType, Status, _register, _size

_RELAY = struct.Struct("<HHB")


def _inner(msg_type: int, raw: bytes, what: str) -> Message:
    cls = _REGISTRY.get(msg_type)
    if cls is None or msg_type == int(MsgType.RELAY):
        raise ProtocolError(f"{what}: message type 0x{msg_type:02X} cannot be relayed")
    return cls.decode(raw)


@_register
@dataclass(frozen=True, slots=True)
class Relay(Message):
    """Send ``command`` over the air to ``target_addr``."""

    token: int
    target_addr: int
    command: Message
    TYPE = MsgType.RELAY
    VERSION = 2

    def payload(self) -> bytes:
        return _RELAY.pack(self.token, self.target_addr, int(self.command.TYPE)) + self.command.payload()

    @classmethod
    def decode(cls, raw: bytes) -> "Relay":
        if len(raw) < _RELAY.size + 2:
            raise ProtocolError(f"Relay: payload of {len(raw)} bytes is too short")
        token, target, t = _RELAY.unpack_from(raw)
        return cls(token, target, _inner(t, raw[_RELAY.size:], "Relay"))


@_register
@dataclass(frozen=True, slots=True)
class RelayReply(Message):
    """The target's ``reply`` to a relayed command, as it came back over the air."""

    token: int
    target_addr: int
    reply: Message
    TYPE = MsgType.RELAY_REPLY
    VERSION = 2

    def payload(self) -> bytes:
        return _RELAY.pack(self.token, self.target_addr, int(self.reply.TYPE)) + self.reply.payload()

    @classmethod
    def decode(cls, raw: bytes) -> "RelayReply":
        if len(raw) < _RELAY.size + 2:
            raise ProtocolError(f"RelayReply: payload of {len(raw)} bytes is too short")
        token, target, t = _RELAY.unpack_from(raw)
        return cls(token, target, _inner(t, raw[_RELAY.size:], "RelayReply"))


_POS = struct.Struct("<Hiii")


@_register
@dataclass(frozen=True, slots=True)
class WritePosition(Message):
    """Store the device's position [mm] (site coordinates)."""

    token: int
    x_mm: int
    y_mm: int
    z_mm: int
    TYPE = MsgType.WRITE_POSITION
    VERSION = 2

    def payload(self) -> bytes:
        return _POS.pack(self.token, self.x_mm, self.y_mm, self.z_mm)

    @classmethod
    def decode(cls, raw: bytes) -> "WritePosition":
        _size(raw, _POS.size, "WritePosition")
        return cls(*_POS.unpack(raw))


@_register
@dataclass(frozen=True, slots=True)
class ReadPosition(Message):
    token: int
    TYPE = MsgType.READ_POSITION
    VERSION = 2

    def payload(self) -> bytes:
        return struct.pack("<H", self.token)

    @classmethod
    def decode(cls, raw: bytes) -> "ReadPosition":
        _size(raw, 2, "ReadPosition")
        return cls(*struct.unpack("<H", raw))


_POSR = struct.Struct("<HBiii")


@_register
@dataclass(frozen=True, slots=True)
class Position(Message):
    """Reply to ReadPosition: status NOT_FOUND (coordinates 0) when none is stored."""

    token: int
    status: Status
    x_mm: int
    y_mm: int
    z_mm: int
    TYPE = MsgType.POSITION
    VERSION = 2

    def payload(self) -> bytes:
        return _POSR.pack(self.token, int(self.status), self.x_mm, self.y_mm, self.z_mm)

    @classmethod
    def decode(cls, raw: bytes) -> "Position":
        _size(raw, _POSR.size, "Position")
        token, status, x, y, z = _POSR.unpack(raw)
        try:
            return cls(token, Status(status), x, y, z)
        except ValueError:
            raise ProtocolError(f"Position: unknown status {status}") from None
