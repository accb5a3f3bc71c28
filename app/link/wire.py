"""Shared parts of the wire protocol: enums, field codecs, the message base and registry.

See app/link/protocol.py and docs/protocol.md.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from enum import IntEnum
from typing import NamedTuple

from app.core.files.ids import is_valid_id
from app.core.site.layout import UwbConfig
from app.errors import ProtocolError
from app.link.framing import encode_frame


class MsgType(IntEnum):
    """Frame type byte."""

    GET_INFO = 0x01
    SET_CONFIG = 0x02
    SET_ROLE = 0x03
    START_RANGING = 0x04
    STOP_RANGING = 0x05
    GET_ANTENNA_DELAY = 0x06
    SET_ANTENNA_DELAY = 0x07
    WRITE_CALIBRATION = 0x08
    READ_CALIBRATION = 0x09
    REBOOT = 0x0A
    SET_LABEL = 0x0B
    SET_MONITOR = 0x0C
    IDENTIFY = 0x0D
    RELAY = 0x0E
    WRITE_POSITION = 0x0F
    READ_POSITION = 0x10
    ACK = 0x40
    INFO = 0x41
    ANTENNA_DELAY = 0x42
    CALIBRATION = 0x43
    RELAY_REPLY = 0x44
    POSITION = 0x45
    EXCHANGE = 0x80
    HEARD_HELLO = 0x81
    HEARD_RESPONSE = 0x82
    HEARD_FINAL = 0x83
    HEARTBEAT = 0x84
    BOOT = 0x85
    OVERHEARD_FINAL = 0x86


class Role(IntEnum):
    """AURA role of a device: talkers range with each other, listeners only listen."""

    TALKER = 1
    LISTENER = 2
    TAG = 3

    @classmethod
    def from_site(cls, role: str) -> "Role":
        """Site role name (anchor, tag, listener) to the device role."""
        return {"anchor": cls.TALKER, "tag": cls.TAG, "listener": cls.LISTENER}[role]


class Status(IntEnum):
    """Result code of a command acknowledgement."""

    OK = 0
    BAD_ARGUMENT = 1
    UNSUPPORTED = 2
    BUSY = 3
    NOT_FOUND = 4


class Side(IntEnum):
    """Which end of an exchange the reporting device was."""

    RESPONDER = 1
    INITIATOR = 2


#: Bytes of a device label on the wire (NUL padded), the longest site id.
LABEL_SIZE = 16
_PRINTABLE = bytes(range(0x21, 0x7F))
_PRINTABLE_SPACE = bytes(range(0x20, 0x7F))


_LABELS: dict[bytes, str] = {}


def _label(raw: bytes, what: str) -> str:
    known = _LABELS.get(raw)  # a site has few labels: decode each once
    if known is not None:
        return known
    text = raw.rstrip(b"\x00")
    if text.translate(None, _PRINTABLE):  # anything left is not printable ASCII
        raise ProtocolError(f"{what}: label bytes {raw!r} are not printable ASCII")
    label = text.decode("ascii")
    if label and not is_valid_id(label, LABEL_SIZE):  # labels become ids: names, never paths
        raise ProtocolError(f"{what}: label {label!r} is not a device id")
    if len(_LABELS) < 4096:
        _LABELS[raw] = label
    return label


def _label_bytes(label: str, size: int = LABEL_SIZE) -> bytes:
    raw = label.encode("ascii")
    if len(raw) > size:
        raise ValueError(f"label {label!r} is longer than {size} characters")
    return raw


def _text(raw: bytes, what: str) -> str:
    text = raw.rstrip(b"\x00")
    if text.translate(None, _PRINTABLE_SPACE):
        raise ProtocolError(f"{what}: text bytes {raw!r} are not printable ASCII")
    return text.decode("ascii")


# --- shared parts -------------------------------------------------------------------------

_CFG = struct.Struct("<BBHHB")


def _pack_config(c: UwbConfig) -> bytes:
    return _CFG.pack(c.channel, c.prf_mhz, c.preamble, c.data_rate_kbps, int(round(c.tx_power_db * 2)))


def _unpack_config(raw: bytes) -> UwbConfig:
    ch, prf, pre, rate, txp = _CFG.unpack(raw)
    return UwbConfig(ch, prf, pre, rate, txp / 2.0)


_DIAG = struct.Struct("<hhIHHHHHh")


class RxDiag(NamedTuple):
    """Receive diagnostics of one frame (DW1000 manual 4.7); immutable.

    rssi_dbm / fp_dbm as the device computed them from the registers: C (cir_power),
    F1..F3 (fp_amp1..3), N from RXPACC (rx_pacc, uncorrected) and the noise (std_noise).
    A NamedTuple rather than a dataclass: every event carries one, and building it is on
    the decoder's hot path.
    """

    rssi_dbm: float
    fp_dbm: float
    cir_power: int
    fp_amp1: int
    fp_amp2: int
    fp_amp3: int
    rx_pacc: int
    std_noise: int
    temperature_c: float

    def pack(self) -> bytes:
        return _DIAG.pack(int(round(self.rssi_dbm * 100)), int(round(self.fp_dbm * 100)), self.cir_power,
                          self.fp_amp1, self.fp_amp2, self.fp_amp3, self.rx_pacc, self.std_noise,
                          int(round(self.temperature_c * 100)))

    @classmethod
    def unpack(cls, raw: bytes) -> "RxDiag":
        r, f, c, a1, a2, a3, n, sn, t = _DIAG.unpack(raw)
        return _new_diag(cls, (r / 100.0, f / 100.0, c, a1, a2, a3, n, sn, t / 100.0))


_new_diag = tuple.__new__
DIAG_SIZE = _DIAG.size


@dataclass(frozen=True, slots=True)
class CalibrationRecord:
    """Calibration coefficients a device keeps in its memory for one configuration."""

    channel: int
    prf_mhz: int
    clock_ppm: float
    hw_delay_ns: float
    a1: float
    a2: float
    a3: float
    a4: float
    antenna_delay_ticks: int
    calibrated_at: int  # unix time [s]

    _S = struct.Struct("<BBffffffHI")

    def pack(self) -> bytes:
        return self._S.pack(self.channel, self.prf_mhz, self.clock_ppm, self.hw_delay_ns,
                            self.a1, self.a2, self.a3, self.a4, self.antenna_delay_ticks, self.calibrated_at)

    @classmethod
    def unpack(cls, raw: bytes) -> "CalibrationRecord":
        v = cls._S.unpack(raw)
        if not all(math.isfinite(x) for x in v[2:8]):
            raise ProtocolError("calibration record holds a value that is not a number")
        return cls(*v)


# --- messages -----------------------------------------------------------------------------

_REGISTRY: dict[int, type] = {}


def _register(cls):
    _REGISTRY[int(cls.TYPE)] = cls
    return cls


class Message:
    """Base of every message: ``encode()`` gives the frame bytes.

    ``VERSION`` is the protocol version that introduced the message type; its frames carry
    that version byte, so a host or device that only knows version 1 counts a version-2 frame
    as an unknown version and skips it instead of misreading it.
    """

    TYPE: MsgType
    VERSION = 1
    __slots__ = ()

    def payload(self) -> bytes:  # pragma: no cover - every subclass overrides
        raise NotImplementedError

    def encode(self) -> bytes:
        """The complete wire frame of this message."""
        return encode_frame(int(self.TYPE), self.payload(), self.VERSION)


def _token_only(name: str, msg_type: MsgType):
    """A command whose payload is only its token."""
    S = struct.Struct("<H")

    @dataclass(frozen=True, slots=True)
    class _Cmd(Message):
        token: int
        TYPE = msg_type

        def payload(self) -> bytes:
            return S.pack(self.token)

        @classmethod
        def decode(cls, raw: bytes):
            _size(raw, S.size, name)
            return cls(*S.unpack(raw))

    _Cmd.__name__ = _Cmd.__qualname__ = name
    return _register(_Cmd)


def _size(raw: bytes, n: int, what: str) -> None:
    if len(raw) != n:
        raise ProtocolError(f"{what}: payload of {len(raw)} bytes, expected {n}")
