"""Messages of the device wire protocol (docs/protocol.md): encoding and strict decoding.

Host-to-device commands carry a ``token`` (u16) that the device echoes in its reply, so a
retried command is recognised and answered again without being executed twice. Device
events carry ``seq`` (u32), the device's event sequence number: consecutive over every
event kind, restarting at 0 with the Boot event after a reboot, so gaps are lost events.
All integers are little-endian. Decoding never trusts the bytes: wrong sizes, unknown
types, out-of-range values and non-ASCII labels raise ProtocolError.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from app.errors import ProtocolError
from app.link.events import (Boot, Exchange, FinalEntry, HeardFinal, HeardHello, HeardResponse,  # noqa: F401
                             Heartbeat)
from app.link.wire import (_CFG, _REGISTRY, CalibrationRecord, Message, MsgType, Role,  # noqa: F401
                           RxDiag, Side, Status, _label, _label_bytes, _pack_config, _register, _size,
                           _text, _token_only, _unpack_config)
from app.link.overheard import Identify, Monitor, OtaEntry, OverheardFinal, SetMonitor  # noqa: F401
from app.link.relay import Position, ReadPosition, Relay, RelayReply, WritePosition  # noqa: F401
from app.core.site.layout import UwbConfig  # noqa: F401  (re-exported for callers building SetConfig)

GetInfo = _token_only("GetInfo", MsgType.GET_INFO)
StartRanging = _token_only("StartRanging", MsgType.START_RANGING)
StopRanging = _token_only("StopRanging", MsgType.STOP_RANGING)
GetAntennaDelay = _token_only("GetAntennaDelay", MsgType.GET_ANTENNA_DELAY)
Reboot = _token_only("Reboot", MsgType.REBOOT)


@_register
@dataclass(frozen=True, slots=True)
class SetConfig(Message):
    token: int
    config: UwbConfig
    TYPE = MsgType.SET_CONFIG

    def payload(self) -> bytes:
        return struct.pack("<H", self.token) + _pack_config(self.config)

    @classmethod
    def decode(cls, raw: bytes) -> "SetConfig":
        _size(raw, 2 + _CFG.size, "SetConfig")
        return cls(struct.unpack_from("<H", raw)[0], _unpack_config(raw[2:]))


@_register
@dataclass(frozen=True, slots=True)
class SetRole(Message):
    token: int
    role: Role
    TYPE = MsgType.SET_ROLE

    def payload(self) -> bytes:
        return struct.pack("<HB", self.token, int(self.role))

    @classmethod
    def decode(cls, raw: bytes) -> "SetRole":
        _size(raw, 3, "SetRole")
        token, role = struct.unpack("<HB", raw)
        try:
            return cls(token, Role(role))
        except ValueError:
            raise ProtocolError(f"SetRole: role {role} is not 1 (talker), 2 (listener) or 3 (tag)") from None


@_register
@dataclass(frozen=True, slots=True)
class SetAntennaDelay(Message):
    token: int
    tx_ticks: int
    rx_ticks: int
    TYPE = MsgType.SET_ANTENNA_DELAY

    def payload(self) -> bytes:
        return struct.pack("<HHH", self.token, self.tx_ticks, self.rx_ticks)

    @classmethod
    def decode(cls, raw: bytes) -> "SetAntennaDelay":
        _size(raw, 6, "SetAntennaDelay")
        return cls(*struct.unpack("<HHH", raw))


@_register
@dataclass(frozen=True, slots=True)
class WriteCalibration(Message):
    token: int
    record: CalibrationRecord
    TYPE = MsgType.WRITE_CALIBRATION

    def payload(self) -> bytes:
        return struct.pack("<H", self.token) + self.record.pack()

    @classmethod
    def decode(cls, raw: bytes) -> "WriteCalibration":
        _size(raw, 2 + CalibrationRecord._S.size, "WriteCalibration")
        return cls(struct.unpack_from("<H", raw)[0], CalibrationRecord.unpack(raw[2:]))


@_register
@dataclass(frozen=True, slots=True)
class ReadCalibration(Message):
    token: int
    channel: int
    prf_mhz: int
    TYPE = MsgType.READ_CALIBRATION

    def payload(self) -> bytes:
        return struct.pack("<HBB", self.token, self.channel, self.prf_mhz)

    @classmethod
    def decode(cls, raw: bytes) -> "ReadCalibration":
        _size(raw, 4, "ReadCalibration")
        return cls(*struct.unpack("<HBB", raw))


@_register
@dataclass(frozen=True, slots=True)
class SetLabel(Message):
    token: int
    label: str
    TYPE = MsgType.SET_LABEL

    def payload(self) -> bytes:
        return struct.pack("<H16s", self.token, _label_bytes(self.label))

    @classmethod
    def decode(cls, raw: bytes) -> "SetLabel":
        _size(raw, 18, "SetLabel")
        token, label = struct.unpack("<H16s", raw)
        return cls(token, _label(label, "SetLabel"))


@_register
@dataclass(frozen=True, slots=True)
class Ack(Message):
    token: int
    command: int
    status: Status
    TYPE = MsgType.ACK

    def payload(self) -> bytes:
        return struct.pack("<HBB", self.token, self.command, int(self.status))

    @classmethod
    def decode(cls, raw: bytes) -> "Ack":
        _size(raw, 4, "Ack")
        token, command, status = struct.unpack("<HBB", raw)
        try:
            return cls(token, command, Status(status))
        except ValueError:
            raise ProtocolError(f"Ack: unknown status {status}") from None


_INFO = struct.Struct("<H8sH16s16s32s12sB7sBHHIH")


@_register
@dataclass(frozen=True, slots=True)
class Info(Message):
    """Device identity and state (reply to GetInfo)."""

    token: int
    eui64: str
    short_addr: int
    label: str
    board: str
    antenna: str
    firmware: str
    role: Role
    config: UwbConfig
    ranging: bool
    antenna_delay_tx: int
    antenna_delay_rx: int
    uptime_ms: int
    boot_count: int
    TYPE = MsgType.INFO

    def payload(self) -> bytes:
        return _INFO.pack(self.token, bytes.fromhex(self.eui64), self.short_addr, _label_bytes(self.label),
                          self.board.encode("ascii")[:16], self.antenna.encode("ascii")[:32],
                          self.firmware.encode("ascii")[:12], int(self.role), _pack_config(self.config),
                          int(self.ranging), self.antenna_delay_tx, self.antenna_delay_rx,
                          self.uptime_ms, self.boot_count)

    @classmethod
    def decode(cls, raw: bytes) -> "Info":
        _size(raw, _INFO.size, "Info")
        (token, eui, short, label, board, antenna, firmware, role, cfg, ranging,
         adt, adr, uptime, boots) = _INFO.unpack(raw)
        try:
            role = Role(role)
        except ValueError:
            raise ProtocolError(f"Info: unknown role {role}") from None
        return cls(token, eui.hex().upper(), short, _label(label, "Info"), _text(board, "Info board"),
                   _text(antenna, "Info antenna"), _text(firmware, "Info firmware"), role,
                   _unpack_config(cfg), bool(ranging), adt, adr, uptime, boots)


@_register
@dataclass(frozen=True, slots=True)
class AntennaDelay(Message):
    token: int
    tx_ticks: int
    rx_ticks: int
    TYPE = MsgType.ANTENNA_DELAY

    def payload(self) -> bytes:
        return struct.pack("<HHH", self.token, self.tx_ticks, self.rx_ticks)

    @classmethod
    def decode(cls, raw: bytes) -> "AntennaDelay":
        _size(raw, 6, "AntennaDelay")
        return cls(*struct.unpack("<HHH", raw))


@_register
@dataclass(frozen=True, slots=True)
class Calibration(Message):
    """Reply to ReadCalibration: status NOT_FOUND (record None) when nothing is stored."""

    token: int
    status: Status
    record: CalibrationRecord | None
    TYPE = MsgType.CALIBRATION

    def payload(self) -> bytes:
        rec = self.record.pack() if self.record is not None else b""
        return struct.pack("<HB", self.token, int(self.status)) + rec

    @classmethod
    def decode(cls, raw: bytes) -> "Calibration":
        if len(raw) not in (3, 3 + CalibrationRecord._S.size):
            raise ProtocolError(f"Calibration: payload of {len(raw)} bytes")
        token, status = struct.unpack_from("<HB", raw)
        try:
            status = Status(status)
        except ValueError:
            raise ProtocolError(f"Calibration: unknown status {status}") from None
        return cls(token, status, CalibrationRecord.unpack(raw[3:]) if len(raw) > 3 else None)


EVENT_TYPES = frozenset({MsgType.EXCHANGE, MsgType.HEARD_HELLO, MsgType.HEARD_RESPONSE,
                         MsgType.HEARD_FINAL, MsgType.HEARTBEAT, MsgType.BOOT, MsgType.OVERHEARD_FINAL})
REPLY_TYPES = frozenset({MsgType.ACK, MsgType.INFO, MsgType.ANTENNA_DELAY, MsgType.CALIBRATION,
                         MsgType.RELAY_REPLY, MsgType.POSITION})

_DECODERS = {t: cls.decode for t, cls in _REGISTRY.items()}


def decode_message(msg_type: int, payload: bytes) -> Message:
    """The message of one frame; ProtocolError for unknown types or invalid contents."""
    dec = _DECODERS.get(msg_type)
    if dec is None:
        raise ProtocolError(f"unknown message type 0x{msg_type:02X}")
    try:
        return dec(payload)
    except struct.error as exc:  # pragma: no cover - sizes are checked first
        raise ProtocolError(f"message 0x{msg_type:02X}: {exc}") from None


def message_class(msg_type: int) -> type:
    """The class registered for a type byte (KeyError if none)."""
    return _REGISTRY[msg_type]
