"""Device events of the wire protocol: exchanges, overheard AURA messages, heartbeat, boot."""

from __future__ import annotations

import struct
from dataclasses import dataclass

from app.core.ranging.constants import WRAP_40
from app.errors import ProtocolError
from app.link.wire import (DIAG_SIZE, Message, MsgType, RxDiag, Side, _label, _label_bytes, _register,
                            _size)

_EXCH = struct.Struct("<IBBHH16s16sH6Qff")
_NONE = 0xFFFFFFFFFFFFFFFF
_SIDES = {1: Side.RESPONDER, 2: Side.INITIATOR}


def _ts(v: int, what: str) -> int | None:
    if v == _NONE:
        return None
    if v >= WRAP_40:
        raise ProtocolError(f"{what}: timestamp {v} does not fit the 40-bit counter")
    return v


def _ts_out(v: int | None) -> int:
    return _NONE if v is None else v


@_register
@dataclass(frozen=True, slots=True)
class Exchange(Message):
    """One DS-TWR exchange the device took part in.

    timestamps: (poll_tx, poll_rx, resp_tx, resp_rx, final_tx, final_rx) [ticks], None where
    the reporting side does not know it. range_m is the device's own estimate (DS-TWR eq. 2
    at the responder, clock-corrected SS-TWR eq. 7 at the initiator); clock_ppm is the
    responder's clock rate relative to the initiator's (NaN when unknown); diag is the
    reporter's reception of the Final (responder) or of the Response (initiator).
    """

    seq: int
    side: Side
    initiator_addr: int
    responder_addr: int
    initiator: str
    responder: str
    slot: int
    timestamps: tuple
    range_m: float
    clock_ppm: float
    diag: RxDiag
    TYPE = MsgType.EXCHANGE

    def payload(self) -> bytes:
        t = self.timestamps
        return _EXCH.pack(self.seq, int(self.side), 0, self.initiator_addr, self.responder_addr,
                          _label_bytes(self.initiator), _label_bytes(self.responder), self.slot,
                          _ts_out(t[0]), _ts_out(t[1]), _ts_out(t[2]), _ts_out(t[3]), _ts_out(t[4]),
                          _ts_out(t[5]), self.range_m, self.clock_ppm) + self.diag.pack()

    @classmethod
    def decode(cls, raw: bytes) -> "Exchange":
        if len(raw) != _EXCH.size + DIAG_SIZE:
            raise ProtocolError(f"Exchange: payload of {len(raw)} bytes, expected {_EXCH.size + DIAG_SIZE}")
        v = _EXCH.unpack_from(raw)
        side = v[1]
        if side != 1 and side != 2:
            raise ProtocolError(f"Exchange: side {side} is not 1 (responder) or 2 (initiator)")
        ts = v[8:14]
        if max(ts) >= WRAP_40:  # absent timestamps (all ones) and out-of-range values
            ts = tuple(_ts(t, "Exchange") for t in ts)
        return cls(v[0], _SIDES[side], v[3], v[4], _label(v[5], "Exchange"), _label(v[6], "Exchange"),
                   v[7], ts, v[14], v[15], RxDiag.unpack(raw[_EXCH.size:]))


_HELLO = struct.Struct("<IH16sHQB")


@_register
@dataclass(frozen=True, slots=True)
class HeardHello(Message):
    """A listener heard a Hello-and-Poll: who polls, the responders in order, its RX time."""

    seq: int
    initiator_addr: int
    initiator: str
    slot: int
    rx_ts: int
    responders: tuple
    diag: RxDiag
    TYPE = MsgType.HEARD_HELLO

    def payload(self) -> bytes:
        n = len(self.responders)
        return (_HELLO.pack(self.seq, self.initiator_addr, _label_bytes(self.initiator), self.slot,
                            self.rx_ts, n) + struct.pack(f"<{n}H", *self.responders) + self.diag.pack())

    @classmethod
    def decode(cls, raw: bytes) -> "HeardHello":
        if len(raw) < _HELLO.size + DIAG_SIZE:
            raise ProtocolError(f"HeardHello: payload of {len(raw)} bytes is too short")
        seq, ia, il, slot, rx, n = _HELLO.unpack_from(raw)
        _size(raw, _HELLO.size + 2 * n + DIAG_SIZE, "HeardHello")
        resp = struct.unpack_from(f"<{n}H", raw, _HELLO.size)
        return cls(seq, ia, _label(il, "HeardHello"), slot, _ts(rx, "HeardHello"), resp,
                   RxDiag.unpack(raw[_HELLO.size + 2 * n:]))


_RESP = struct.Struct("<IH16sHHQQf")


@_register
@dataclass(frozen=True, slots=True)
class HeardResponse(Message):
    """A listener heard a Response: reply delay (responder ticks) and clock factor [ppm]."""

    seq: int
    responder_addr: int
    responder: str
    initiator_addr: int
    slot: int
    rx_ts: int
    reply_delay_ticks: int
    clock_ppm: float
    diag: RxDiag
    TYPE = MsgType.HEARD_RESPONSE

    def payload(self) -> bytes:
        return _RESP.pack(self.seq, self.responder_addr, _label_bytes(self.responder), self.initiator_addr,
                          self.slot, self.rx_ts, self.reply_delay_ticks, self.clock_ppm) + self.diag.pack()

    @classmethod
    def decode(cls, raw: bytes) -> "HeardResponse":
        _size(raw, _RESP.size + DIAG_SIZE, "HeardResponse")
        seq, ra, rl, ia, slot, rx, dly, ppm = _RESP.unpack_from(raw)
        return cls(seq, ra, _label(rl, "HeardResponse"), ia, slot, _ts(rx, "HeardResponse"),
                   _ts(dly, "HeardResponse"), ppm, RxDiag.unpack(raw[_RESP.size:]))


_FINAL = struct.Struct("<IHHQQQB")
_FINAL_ENTRY = struct.Struct("<HQf")


@dataclass(frozen=True, slots=True)
class FinalEntry:
    """One responder's part of a Final: its Response RX time (initiator ticks) and ToF [ticks]."""

    responder_addr: int
    resp_rx: int
    tof_ticks: float


@_register
@dataclass(frozen=True, slots=True)
class HeardFinal(Message):
    """A listener heard a Final: poll_tx, final_tx and per responder resp_rx and the SS-TWR ToF."""

    seq: int
    initiator_addr: int
    slot: int
    rx_ts: int
    poll_tx: int
    final_tx: int
    entries: tuple
    diag: RxDiag
    TYPE = MsgType.HEARD_FINAL

    def payload(self) -> bytes:
        parts = [_FINAL.pack(self.seq, self.initiator_addr, self.slot, self.rx_ts, self.poll_tx,
                             self.final_tx, len(self.entries))]
        parts += [_FINAL_ENTRY.pack(e.responder_addr, e.resp_rx, e.tof_ticks) for e in self.entries]
        parts.append(self.diag.pack())
        return b"".join(parts)

    @classmethod
    def decode(cls, raw: bytes) -> "HeardFinal":
        if len(raw) < _FINAL.size + DIAG_SIZE:
            raise ProtocolError(f"HeardFinal: payload of {len(raw)} bytes is too short")
        seq, ia, slot, rx, ptx, ftx, n = _FINAL.unpack_from(raw)
        _size(raw, _FINAL.size + n * _FINAL_ENTRY.size + DIAG_SIZE, "HeardFinal")
        entries = []
        for k in range(n):
            a, t, tof = _FINAL_ENTRY.unpack_from(raw, _FINAL.size + k * _FINAL_ENTRY.size)
            entries.append(FinalEntry(a, _ts(t, "HeardFinal"), tof))
        off = _FINAL.size + n * _FINAL_ENTRY.size
        return cls(seq, ia, slot, _ts(rx, "HeardFinal"), _ts(ptx, "HeardFinal"), _ts(ftx, "HeardFinal"),
                   tuple(entries), RxDiag.unpack(raw[off:]))


_HB = struct.Struct("<IIHIIB")


@_register
@dataclass(frozen=True, slots=True)
class Heartbeat(Message):
    """Sent once a second: uptime, events waiting in the device buffer, events it had to drop."""

    seq: int
    uptime_ms: int
    buffered: int
    overflow_dropped: int
    exchanges: int
    ranging: bool
    TYPE = MsgType.HEARTBEAT

    def payload(self) -> bytes:
        return _HB.pack(self.seq, self.uptime_ms, self.buffered, self.overflow_dropped, self.exchanges,
                        int(self.ranging))

    @classmethod
    def decode(cls, raw: bytes) -> "Heartbeat":
        _size(raw, _HB.size, "Heartbeat")
        seq, up, buf, drop, n, rng = _HB.unpack(raw)
        return cls(seq, up, buf, drop, n, bool(rng))


_BOOT = struct.Struct("<I8sH16sHB")


@_register
@dataclass(frozen=True, slots=True)
class Boot(Message):
    """First event after power-up or reboot (seq 0): the sequence restarts here."""

    seq: int
    eui64: str
    short_addr: int
    label: str
    boot_count: int
    reason: int  # 0 power-on, 1 commanded reboot, 2 watchdog
    TYPE = MsgType.BOOT

    def payload(self) -> bytes:
        return _BOOT.pack(self.seq, bytes.fromhex(self.eui64), self.short_addr, _label_bytes(self.label),
                          self.boot_count, self.reason)

    @classmethod
    def decode(cls, raw: bytes) -> "Boot":
        _size(raw, _BOOT.size, "Boot")
        seq, eui, short, label, boots, reason = _BOOT.unpack(raw)
        return cls(seq, eui.hex().upper(), short, _label(label, "Boot"), boots, reason)
