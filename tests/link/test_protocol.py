"""Wire protocol: golden frames for every message type, strict decoding, decoder fuzzing."""

from __future__ import annotations

import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.core.site.layout import UwbConfig
from app.errors import ProtocolError
from app.link import protocol as P
from app.link.framing import MAX_ENCODED, MAX_PAYLOAD, FrameDecoder, crc16, encode_frame

D = P.RxDiag(-80.5, -82.25, 1640, 8000, 8100, 7900, 123, 40, 25.5)
CAL = P.CalibrationRecord(5, 64, 2.5, 0.75, -0.1021, 0.104, 75.85, -0.0179, 16440, 1765000000)
CFG = UwbConfig(5, 64, 128, 6800, 15.0)
MESSAGES = [
    P.GetInfo(1), P.SetConfig(2, CFG), P.SetRole(3, P.Role.LISTENER),
    P.StartRanging(4), P.StopRanging(5), P.GetAntennaDelay(6), P.SetAntennaDelay(7, 16436, 16440),
    P.WriteCalibration(8, CAL), P.ReadCalibration(9, 5, 64), P.Reboot(10), P.SetLabel(11, "A1"),
    P.Ack(12, 0x0B, P.Status.OK),
    P.Info(13, "DECA0123456789AB", 0x89AB, "A1", "DWM1001-DEV", "DWM1001 integrated chip antenna",
           "aura-1.4.2", P.Role.TALKER, CFG, True, 16436, 16436, 123456, 2),
    P.AntennaDelay(14, 16436, 16440), P.Calibration(15, P.Status.OK, CAL),
    P.Calibration(16, P.Status.NOT_FOUND, None),
    P.Exchange(17, P.Side.RESPONDER, 0x1234, 0x5678, "A1", "A2", 300, (1, 2, 3, 4, 5, (1 << 40) - 1), 4.25, 5.5, D),
    P.Exchange(18, P.Side.INITIATOR, 0x1234, 0x5678, "A1", "A2", 300, (1, None, None, 4, 5, None), 4.25,
               float("nan"), D),
    P.HeardHello(19, 0x1234, "A1", 300, 1000, (0x5678, 0x9ABC), D),
    P.HeardResponse(20, 0x5678, "A2", 0x1234, 300, 2000, 31232, -1.5, D),
    P.HeardFinal(21, 0x1234, 300, 3000, 1, 5, (P.FinalEntry(0x5678, 4, 640.5),), D),
    P.Heartbeat(22, 5000, 3, 0, 120, True),
    P.Boot(0, "DECA0123456789AB", 0x89AB, "A1", 2, 1),
    P.SetMonitor(23, P.Monitor.FINALS), P.Identify(24, 5),
    P.OverheardFinal(25, 0x1234, "A1", 300, 3000, 1, 5, (
        P.OtaEntry(0x5678, "A2", 4, 31232, 640.5, -1.5, -80.25, -81.75),
        P.OtaEntry(0x9ABC, "9ABC", 6, None, 700.25, float("nan"), -90.0, -95.5)), D),
    P.Relay(26, 0x5678, P.WritePosition(9, 1500, -2500, 4100)),
    P.RelayReply(26, 0x5678, P.Ack(9, 0x0F, P.Status.OK)),
    P.WritePosition(27, 1500, -2500, 4100), P.ReadPosition(28), P.Position(29, P.Status.OK, 1500, -2500, 4100),
]
OF_MSG = next(m for m in MESSAGES if isinstance(m, P.OverheardFinal))
GOLDEN = [
    ('GetInfo', 'c0010102000100b83fc0'),
    ('SetConfig', 'c001020900020005408000901a1e3c81c0'),
    ('SetRole', 'c0010303000300028f10c0'),
    ('StartRanging', 'c00104020004001ae3c0'),
    ('StopRanging', 'c00105020005007a7ac0'),
    ('GetAntennaDelay', 'c0010602000600fbc1c0'),
    ('SetAntennaDelay', 'c0010706000700344038401048c0'),
    ('WriteCalibration', 'c00108220008000540000020400000403fce19d1bdf4fdd43d33b3974205a392bc384040c333697f7ec0'),
    ('ReadCalibration', 'c00109040009000540c61fc0'),
    ('Reboot', 'c0010a02000a00bd0fc0'),
    ('SetLabel', 'c0010b12000b004131000000000000000000000000000067fbc0'),
    ('Ack', 'c0014004000c000b00683ec0'),
    ('Info', 'c001416b000d00deca0123456789abab894131000000000000000000000000000044574d313030312d444556000000000044574d3130303120696e7465677261746564206368697020616e74656e6e6100617572612d312e342e3200000105408000901a1e013440344040e2010002000165c0'),
    ('AntennaDelay', 'c0014206000e0034403840e728c0'),
    ('Calibration', 'c0014323000f00000540000020400000403fce19d1bdf4fdd43d33b3974205a392bc384040c333693bbbc0'),
    ('Calibration', 'c0014303001000046a00c0'),
    ('Exchange', 'c0018078001100000001003412785641310000000000000000000000000000413200000000000000000000000000002c0101000000000000000200000000000000030000000000000004000000000000000500000000000000ffffffffff000000000088400000b0408ee0dfdf68060000401fa41fdc1e7b002800f6095679c0'),
    ('Exchange', 'c0018078001200000002003412785641310000000000000000000000000000413200000000000000000000000000002c010100000000000000ffffffffffffffffffffffffffffffff04000000000000000500000000000000ffffffffffffffff000088400000dbdc7f8ee0dfdf68060000401fa41fdc1e7b002800f6090ec3c0'),
    ('HeardHello', 'c001813900130000003412413100000000000000000000000000002c01e803000000000000027856bc9a8ee0dfdf68060000401fa41fdc1e7b002800f609fe60c0'),
    ('HeardResponse', 'c0018242001400000078564132000000000000000000000000000034122c01d007000000000000007a0000000000000000dbdcbf8ee0dfdf68060000401fa41fdc1e7b002800f6096c03c0'),
    ('HeardFinal', 'c0018343001500000034122c01b80b000000000000010000000000000005000000000000000178560400000000000000002020448ee0dfdf68060000401fa41fdc1e7b002800f6093149c0'),
    ('Heartbeat', 'c0018413001600000088130000030000000000780000000151c5c0'),
    ('Boot', 'c00185210000000000deca0123456789abab8941310000000000000000000000000000020001b3b8c0'),
    ('SetMonitor', 'c0020c0300170001cea2c0'),
    ('Identify', 'c0020d0300180005dbdd8bc0'),
    ('OverheardFinal', 'c002869900190000003412413100000000000000000000000000002c01b80b00000000000001000000000000000500000000000000027856413200000000000000000000000000000400000000000000007a0000002020440000dbdcbfa7e011e0bc9a394142430000000000000000000000000600000000000000ffffffff00102f440000dbdc7fd8dcb2da8ee0dfdf68060000401fa41fdc1e7b002800f6098c2ec0'),
    ('Relay', 'c0020e13001a0078560f0900dc0500003cf6ffff04100000593ec0'),
    ('RelayReply', 'c0024409001a0078564009000f0067acc0'),
    ('WritePosition', 'c0020f0e001b00dc0500003cf6ffff04100000dbdcb0c0'),
    ('ReadPosition', 'c0021002001c007c2ac0'),
    ('Position', 'c002450f001d0000dc0500003cf6ffff04100000dfccc0'),
]


def _same(a, b) -> bool:
    """Equality that treats NaN == NaN (the initiator's unknown clock factor)."""
    if type(a) is not type(b):
        return False
    for name in a.__dataclass_fields__:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, tuple) and x and hasattr(x[0], "__dataclass_fields__"):
            if len(x) != len(y) or not all(_same(u, v) for u, v in zip(x, y)):
                return False
        elif isinstance(x, float) and math.isnan(x):
            if not (isinstance(y, float) and math.isnan(y)):
                return False
        elif x != y:
            return False
    return True


def _crc_bitwise(data: bytes) -> int:
    """CRC-16/CCITT-FALSE written out bit by bit (independent of binascii)."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def test_crc_is_ccitt_false():
    assert crc16(b"123456789") == 0x29B1 == _crc_bitwise(b"123456789")


def test_every_message_type_has_a_golden_frame():
    types = {int(type(m).TYPE) for m in MESSAGES}
    assert types == {int(t) for t in P.MsgType}
    assert len(GOLDEN) == len(MESSAGES)


@pytest.mark.parametrize("msg,golden", list(zip(MESSAGES, GOLDEN)), ids=[g[0] for g in GOLDEN])
def test_golden_frames_encode_and_decode(msg, golden):
    name, hexbytes = golden
    assert type(msg).__name__ == name
    frame = bytes.fromhex(hexbytes)
    assert msg.encode() == frame
    (t, payload), = FrameDecoder().feed(frame)
    assert t == int(type(msg).TYPE)
    back = P.decode_message(t, payload)
    assert type(back) is type(msg)
    assert back.encode() == frame  # float32 fields round, so compare what goes on the wire
    if name not in ("WriteCalibration", "Calibration"):
        assert _same(back, msg)


def test_get_info_frame_built_by_hand():
    body = bytes([1, 0x01]) + struct.pack("<H", 2) + struct.pack("<H", 1)
    body += struct.pack("<H", _crc_bitwise(body))
    stuffed = body.replace(b"\xdb", b"\xdb\xdd").replace(b"\xc0", b"\xdb\xdc")
    assert P.GetInfo(1).encode() == b"\xc0" + stuffed + b"\xc0"


def test_exchange_fields_sit_where_the_document_says():
    frame = MESSAGES[16].encode()
    (t, p), = FrameDecoder().feed(frame)
    seq, side, _flags, ia, ra = struct.unpack_from("<IBBHH", p)
    assert (seq, side, ia, ra) == (17, 1, 0x1234, 0x5678)
    assert p[10:26].rstrip(b"\0") == b"A1" and p[26:42].rstrip(b"\0") == b"A2"
    ts = struct.unpack_from("<6Q", p, 44)
    assert ts == (1, 2, 3, 4, 5, (1 << 40) - 1)


@pytest.mark.parametrize("raw,why", [
    (b"", "payload"), (b"\x00" * 5, "payload"),
])
def test_short_payloads_are_protocol_errors(raw, why):
    with pytest.raises(ProtocolError, match=why):
        P.decode_message(int(P.MsgType.EXCHANGE), raw)


def test_bad_values_are_protocol_errors():
    good = bytearray(MESSAGES[16].payload())
    bad_side = bytearray(good)
    bad_side[4] = 9
    with pytest.raises(ProtocolError, match="side"):
        P.decode_message(int(P.MsgType.EXCHANGE), bytes(bad_side))
    big_ts = bytearray(good)
    big_ts[44:52] = struct.pack("<Q", 1 << 41)
    with pytest.raises(ProtocolError, match="40-bit"):
        P.decode_message(int(P.MsgType.EXCHANGE), bytes(big_ts))
    bad_label = bytearray(good)
    bad_label[10] = 0x07
    with pytest.raises(ProtocolError, match="label"):
        P.decode_message(int(P.MsgType.EXCHANGE), bytes(bad_label))
    with pytest.raises(ProtocolError, match="unknown message type"):
        P.decode_message(0x7F, b"")


# --- the frame decoder --------------------------------------------------------------------

FRAMES = [m.encode() for m in MESSAGES]


def _reencode(t: int, p: bytes) -> bytes:
    cls = P._REGISTRY.get(t)
    return encode_frame(t, p, cls.VERSION if cls is not None else 1)


def _decode_all(chunks) -> list[bytes]:
    dec = FrameDecoder()
    out = []
    for c in chunks:
        out += [_reencode(t, p) for t, p in dec.feed(c)]
        assert dec.pending <= MAX_ENCODED
    return out


def test_garbage_between_frames_loses_nothing():
    stream = b"\x00\xff\xc0\xdb\x12" + FRAMES[16] + b"garbage\xc0\xc0xx" + FRAMES[17] + b"\xdb"
    assert _decode_all([stream]) == [FRAMES[16], FRAMES[17]]


def test_a_dropped_byte_loses_only_that_frame():
    broken = FRAMES[16][:30] + FRAMES[16][31:]
    dec = FrameDecoder()
    got = dec.feed(FRAMES[15] + broken + FRAMES[17])
    assert [_reencode(t, p) for t, p in got] == [FRAMES[15], FRAMES[17]]
    assert dec.stats.rejected == 1


def test_a_dropped_end_byte_does_not_merge_frames():
    stream = FRAMES[16][:-1] + FRAMES[17]  # trailing END lost: the next frame's leading END still splits
    assert _decode_all([stream]) == [FRAMES[16], FRAMES[17]]


def test_truncated_frame_then_resync():
    stream = FRAMES[16][: len(FRAMES[16]) // 2] + FRAMES[17]
    assert _decode_all([stream]) == [FRAMES[17]]


def test_oversized_run_is_dropped_with_bounded_memory():
    dec = FrameDecoder()
    for _ in range(10):
        assert dec.feed(b"\x55" * 1000) == []
        assert dec.pending <= MAX_ENCODED
    got = dec.feed(b"\x55" * 10 + FRAMES[0])
    assert [encode_frame(t, p) for t, p in got] == [FRAMES[0]]
    assert dec.stats.oversized >= 1


def test_payload_limit():
    with pytest.raises(ValueError):
        encode_frame(0x80, b"\0" * (MAX_PAYLOAD + 1))


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=4000), st.lists(st.integers(1, 64), max_size=40))
def test_decoder_never_crashes_on_random_bytes(data, cuts):
    dec = FrameDecoder()
    pos = 0
    for c in cuts + [len(data)]:
        for t, p in dec.feed(data[pos:pos + c]):
            try:
                P.decode_message(t, p)
            except ProtocolError:
                pass
        pos += c
        assert dec.pending <= MAX_ENCODED


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(range(len(FRAMES))), st.binary(max_size=60)), min_size=1, max_size=25),
       st.lists(st.integers(1, 200), max_size=50))
def test_decoder_always_resynchronises(items, cuts):
    """Frames separated by arbitrary garbage all come out, whatever the read boundaries."""
    stream = b"".join(garbage + FRAMES[i] for i, garbage in items)
    chunks, pos = [], 0
    for c in cuts:
        chunks.append(stream[pos:pos + c])
        pos += c
    chunks.append(stream[pos:])
    got = _decode_all(chunks)
    want = [FRAMES[i] for i, _ in items]
    it = iter(got)
    assert all(any(w == g for g in it) for w in want)  # every frame, in order
    assert len(got) - len(want) <= sum(len(g) for _, g in items) // 6  # only garbage-born extras


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(sorted(int(t) for t in P.MsgType)), st.binary(max_size=300))
def test_message_decoding_rejects_or_accepts_never_crashes(msg_type, payload):
    try:
        msg = P.decode_message(msg_type, payload)
    except ProtocolError:
        return
    assert int(type(msg).TYPE) == msg_type


@settings(max_examples=100, deadline=None)
@given(st.integers(0, len(FRAMES) - 1), st.integers(0, 10_000))
def test_any_single_byte_drop_loses_at_most_that_frame(i, where):
    frame = FRAMES[i]
    k = 1 + where % (len(frame) - 2)
    stream = FRAMES[0] + frame[:k] + frame[k + 1:] + FRAMES[1]
    got = _decode_all([stream])
    assert got[0] == FRAMES[0] and got[-1] == FRAMES[1]
    assert len(got) == 2


# --- protocol version 2: the gateway messages ----------------------------------------------

def test_overheard_final_fields_sit_where_the_document_says():
    """Built field by field from docs/protocol.md ("Version 2"), not with the codec."""
    msg = OF_MSG
    head = struct.pack("<IH16sHQQQB", 25, 0x1234, b"A1", 300, 3000, 1, 5, 2)
    e1 = struct.pack("<H16sQIffhh", 0x5678, b"A2", 4, 31232, 640.5, -1.5, -8025, -8175)
    e2 = struct.pack("<H16sQIffhh", 0x9ABC, b"9ABC", 6, 0xFFFFFFFF, 700.25, float("nan"), -9000, -9550)
    assert msg.payload() == head + e1 + e2 + D.pack()
    frame = msg.encode()
    assert frame[1] == 2 and frame[2] == 0x86  # version-2 frame, type byte
    back = P.decode_message(0x86, msg.payload())
    assert back.entries[0].reply_delay_ticks == 31232 and back.entries[1].reply_delay_ticks is None
    assert math.isnan(back.entries[1].clock_ppm)
    # ToF in ticks times 15.65 ps times c in air (the initiator's eq. 7 range)
    assert back.entries[0].range_m == pytest.approx(640.5 / (128 * 499.2e6) * 299_702_547.0, rel=1e-12)


def test_version_1_frames_are_unchanged_and_unknown_versions_are_skipped():
    assert [f[1] for f in FRAMES] == [1] * 23 + [2] * 8  # the version-1 messages keep byte 1
    body = bytearray(encode_frame(0x86, OF_MSG.payload(), 3))
    dec = FrameDecoder()
    assert dec.feed(bytes(body) + FRAMES[0]) == [(0x01, MESSAGES[0].payload())]
    assert dec.stats.bad_version == 1


def test_overheard_final_rejects_bad_entries():
    good = OF_MSG.payload()
    with pytest.raises(ProtocolError, match="payload"):
        P.decode_message(0x86, good[:-1])
    no_rx = bytearray(good)
    off = struct.calcsize("<IH16sHQQQB") + 18
    no_rx[off:off + 8] = b"\xff" * 8
    with pytest.raises(ProtocolError, match="Response time"):
        P.decode_message(0x86, bytes(no_rx))
    with pytest.raises(ProtocolError, match="level 7"):
        P.decode_message(0x0C, struct.pack("<HB", 1, 7))
