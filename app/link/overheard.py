"""Protocol version 2: the gateway messages (docs/protocol.md, "Version 2").

* ``OverheardFinal`` (event 0x86): a device in monitor mode heard a Final. The Final of a
  version-2 initiator carries, per responder, its Response RX time, the reply delay and clock
  factor the responder sent, the initiator's clock-corrected SS-TWR ToF (paper eq. 7) and the
  initiator's RX level of that Response (rssi / fp, for the bias-shape correction, eq. 8). The
  monitoring device adds the labels it has learnt, its own RX time and its diagnostics.
* ``SetMonitor`` (command 0x0C): what a device reports of the traffic it overhears (off, the
  Finals only: the gateway mode, or everything).
* ``Identify`` (command 0x0D): blink the LEDs and beep for a number of seconds, so the
  technician finds which box is which.

Frames of these types carry version byte 2; every version-1 message is unchanged.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from enum import IntEnum

from app.core.ranging.constants import TICK_S, WRAP_40, SPEED_OF_LIGHT_AIR_M_S
from app.errors import ProtocolError
from app.link.wire import DIAG_SIZE, Message, MsgType, RxDiag, _label, _label_bytes, _register, _size

_NONE64 = 0xFFFFFFFFFFFFFFFF
_NONE32 = 0xFFFFFFFF


class Monitor(IntEnum):
    """What a device reports of the AURA traffic it overhears."""

    OFF = 0  # its own exchanges only (default of anchors and tags)
    FINALS = 1  # plus one OverheardFinal per Final heard (gateway mode: all a range needs)
    ALL = 2  # plus HeardHello and HeardResponse (default of listeners)


@_register
@dataclass(frozen=True, slots=True)
class SetMonitor(Message):
    token: int
    level: Monitor
    TYPE = MsgType.SET_MONITOR
    VERSION = 2

    def payload(self) -> bytes:
        return struct.pack("<HB", self.token, int(self.level))

    @classmethod
    def decode(cls, raw: bytes) -> "SetMonitor":
        _size(raw, 3, "SetMonitor")
        token, level = struct.unpack("<HB", raw)
        try:
            return cls(token, Monitor(level))
        except ValueError:
            raise ProtocolError(f"SetMonitor: level {level} is not 0 (off), 1 (finals) or 2 (all)") from None


@_register
@dataclass(frozen=True, slots=True)
class Identify(Message):
    """Blink and beep for ``seconds`` (0 stops)."""

    token: int
    seconds: int
    TYPE = MsgType.IDENTIFY
    VERSION = 2

    def payload(self) -> bytes:
        return struct.pack("<HB", self.token, self.seconds)

    @classmethod
    def decode(cls, raw: bytes) -> "Identify":
        _size(raw, 3, "Identify")
        return cls(*struct.unpack("<HB", raw))


@dataclass(frozen=True, slots=True)
class OtaEntry:
    """One responder's part of a version-2 Final.

    resp_rx [initiator ticks]; reply_delay_ticks [responder ticks] and clock_ppm (the
    responder's clock relative to the initiator's, as the responder sent it) are None / NaN
    when the initiator did not have them; tof_ticks is eq. 7 with that factor (eq. 1 without);
    rssi_dbm / fp_dbm are the initiator's reception of the Response.
    """

    responder_addr: int
    responder: str
    resp_rx: int
    reply_delay_ticks: int | None
    tof_ticks: float
    clock_ppm: float
    rssi_dbm: float
    fp_dbm: float

    @property
    def range_m(self) -> float:
        """The initiator's range [m] (ToF times the speed of light in air)."""
        return self.tof_ticks * TICK_S * SPEED_OF_LIGHT_AIR_M_S


_OF = struct.Struct("<IH16sHQQQB")
_OFE = struct.Struct("<H16sQIffhh")


def _ts(v: int, what: str) -> int | None:
    if v == _NONE64:
        return None
    if v >= WRAP_40:
        raise ProtocolError(f"{what}: timestamp {v} does not fit the 40-bit counter")
    return v


@_register
@dataclass(frozen=True, slots=True)
class OverheardFinal(Message):
    """A monitoring device heard a Final: every range of that slot, named by label."""

    seq: int
    initiator_addr: int
    initiator: str
    slot: int
    rx_ts: int | None
    poll_tx: int | None
    final_tx: int | None
    entries: tuple
    diag: RxDiag
    TYPE = MsgType.OVERHEARD_FINAL
    VERSION = 2

    def payload(self) -> bytes:
        ts = [_NONE64 if v is None else v for v in (self.rx_ts, self.poll_tx, self.final_tx)]
        parts = [_OF.pack(self.seq, self.initiator_addr, _label_bytes(self.initiator), self.slot, *ts,
                          len(self.entries))]
        for e in self.entries:
            parts.append(_OFE.pack(e.responder_addr, _label_bytes(e.responder), e.resp_rx,
                                   _NONE32 if e.reply_delay_ticks is None else e.reply_delay_ticks,
                                   e.tof_ticks, e.clock_ppm, int(round(e.rssi_dbm * 100)),
                                   int(round(e.fp_dbm * 100))))
        parts.append(self.diag.pack())
        return b"".join(parts)

    @classmethod
    def decode(cls, raw: bytes) -> "OverheardFinal":
        if len(raw) < _OF.size + DIAG_SIZE:
            raise ProtocolError(f"OverheardFinal: payload of {len(raw)} bytes is too short")
        seq, ia, il, slot, rx, ptx, ftx, n = _OF.unpack_from(raw)
        _size(raw, _OF.size + n * _OFE.size + DIAG_SIZE, "OverheardFinal")
        entries = []
        for k in range(n):
            a, lab, rrx, dly, tof, ppm, rssi, fp = _OFE.unpack_from(raw, _OF.size + k * _OFE.size)
            rrx = _ts(rrx, "OverheardFinal")
            if rrx is None or not math.isfinite(tof):
                raise ProtocolError("OverheardFinal: an entry without its Response time or ToF")
            entries.append(OtaEntry(a, _label(lab, "OverheardFinal"), rrx, None if dly == _NONE32 else dly,
                                    tof, ppm, rssi / 100.0, fp / 100.0))
        off = _OF.size + n * _OFE.size
        return cls(seq, ia, _label(il, "OverheardFinal"), slot, _ts(rx, "OverheardFinal"),
                   _ts(ptx, "OverheardFinal"), _ts(ftx, "OverheardFinal"), tuple(entries),
                   RxDiag.unpack(raw[off:]))
