"""Frames on the serial line: SLIP byte stuffing (RFC 1055), a header and a CRC.

One frame on the wire::

    END | stuffed( version:u8  type:u8  length:u16le  payload[length]  crc:u16le ) | END

``crc`` is CRC-16/CCITT-FALSE (polynomial 0x1021, initial value 0xFFFF) over version, type,
length and payload. Every frame starts *and* ends with END (0xC0), so a lost END byte never
merges two frames, and garbage before a frame is flushed by its leading END. Inside the
frame END is sent as ESC ESC_END (0xDB 0xDC) and ESC as ESC ESC_ESC (0xDB 0xDD).

The decoder is incremental and untrusting: it keeps at most one maximal encoded frame of
unterminated bytes (more is garbage and is dropped), and a chunk between two END bytes that
fails any check (bad escape, short, bad length, bad CRC, unknown version) is counted and
skipped; decoding simply continues at the next END. So it resynchronises after garbage,
truncation or a dropped byte, losing only the frames those bytes touched.
"""

from __future__ import annotations

import binascii
import struct
from dataclasses import dataclass

END = 0xC0
ESC = 0xDB
ESC_END = 0xDC
ESC_ESC = 0xDD

_END_B = b"\xc0"
_ESC_B = b"\xdb"
_ESC_END_B = b"\xdb\xdc"
_ESC_ESC_B = b"\xdb\xdd"

PROTOCOL_VERSION = 1
#: Versions this decoder understands: 2 added the gateway messages (docs/protocol.md).
PROTOCOL_VERSIONS = frozenset({1, 2})
HEADER = struct.Struct("<BBH")
#: Largest payload a frame may carry [bytes].
MAX_PAYLOAD = 1024
#: Largest stuffed frame: every byte escaped, plus two END bytes.
MAX_ENCODED = 2 * (HEADER.size + MAX_PAYLOAD + 2) + 2


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE of ``data`` (check value of b"123456789" is 0x29B1)."""
    return binascii.crc_hqx(data, 0xFFFF)


def encode_frame(msg_type: int, payload: bytes, version: int = PROTOCOL_VERSION) -> bytes:
    """The wire bytes of one frame (leading and trailing END included)."""
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"payload of {len(payload)} bytes exceeds the {MAX_PAYLOAD}-byte frame limit")
    body = HEADER.pack(version, msg_type, len(payload)) + payload
    body += struct.pack("<H", binascii.crc_hqx(body, 0xFFFF))
    if 0xDB in body:
        body = body.replace(_ESC_B, _ESC_ESC_B)
    if 0xC0 in body:
        body = body.replace(_END_B, _ESC_END_B)
    return _END_B + body + _END_B


@dataclass
class DecoderStats:
    """What the decoder has seen; every rejected chunk is counted once, by its first fault."""

    frames: int = 0
    bytes_in: int = 0
    bad_escape: int = 0
    too_short: int = 0
    bad_length: int = 0
    bad_crc: int = 0
    bad_version: int = 0
    oversized: int = 0
    dropped_bytes: int = 0

    @property
    def rejected(self) -> int:
        """Chunks between END bytes that were not valid frames."""
        return (self.bad_escape + self.too_short + self.bad_length + self.bad_crc
                + self.bad_version + self.oversized)


class FrameDecoder:
    """Incremental frame decoder: ``feed(bytes)`` returns the complete frames found.

    Each frame is returned as ``(msg_type, payload)``. Memory is bounded by MAX_ENCODED.
    """

    __slots__ = ("_buf", "_discarding", "stats")

    def __init__(self) -> None:
        self._buf = b""
        self._discarding = False
        self.stats = DecoderStats()

    def reset(self) -> None:
        """Forget a partial frame (e.g. after the port was re-opened)."""
        if self._buf:
            self.stats.dropped_bytes += len(self._buf)
        self._buf = b""
        self._discarding = False

    def feed(self, data: bytes) -> list[tuple[int, bytes]]:
        """Add received bytes; return the frames completed by them, in order."""
        st = self.stats
        st.bytes_in += len(data)
        if 0xC0 not in data:
            if self._discarding:
                st.dropped_bytes += len(data)
                return []
            self._buf += data
            if len(self._buf) > MAX_ENCODED:
                # No END in sight: this cannot be a frame; drop it and wait for the next END.
                st.oversized += 1
                st.dropped_bytes += len(self._buf)
                self._buf = b""
                self._discarding = True
            return []
        chunks = (self._buf + data).split(_END_B)
        self._buf = chunks.pop()
        if len(self._buf) > MAX_ENCODED:
            st.oversized += 1
            st.dropped_bytes += len(self._buf)
            self._buf = b""
            self._discarding = True
        else:
            first_discarded = self._discarding
            self._discarding = False
            if first_discarded and chunks:
                # The bytes before the first END belong to the oversized run being dropped.
                st.dropped_bytes += len(chunks[0])
                chunks[0] = b""
        out = []
        crc = binascii.crc_hqx
        for chunk in chunks:
            if not chunk:
                continue
            if 0xDB in chunk:
                n_esc = chunk.count(_ESC_B)
                if n_esc != chunk.count(_ESC_END_B) + chunk.count(_ESC_ESC_B):
                    st.bad_escape += 1
                    st.dropped_bytes += len(chunk)
                    continue
                chunk = chunk.replace(_ESC_END_B, _END_B).replace(_ESC_ESC_B, _ESC_B)
            n = len(chunk)
            if n < 6:
                st.too_short += 1
                st.dropped_bytes += n
                continue
            if chunk[2] | (chunk[3] << 8) != n - 6:
                st.bad_length += 1
                st.dropped_bytes += n
                continue
            if crc(chunk[:-2], 0xFFFF) != chunk[-2] | (chunk[-1] << 8):
                st.bad_crc += 1
                st.dropped_bytes += n
                continue
            if chunk[0] not in PROTOCOL_VERSIONS:
                st.bad_version += 1
                st.dropped_bytes += n
                continue
            out.append((chunk[1], chunk[4:-2]))
        st.frames += len(out)
        return out

    @property
    def pending(self) -> int:
        """Bytes of an unterminated frame held (at most MAX_ENCODED)."""
        return len(self._buf)
