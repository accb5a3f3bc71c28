"""The stock DWM1001 PANS firmware's UART shell: ``lec`` lines, ``aps`` / ``apg``, the session.

A DWM1001 board running Decawave's PANS firmware speaks a text shell at 115200 8N1 once it
has seen Enter twice within a second (prompt ``dwm> ``). ``lec`` toggles a stream of lines::

    DIST,4,AN0,022E,7.94,8.03,0.00,3.44,AN1,9280,...,AN3,5431,0.00,0.00,0.00,8.73,POS,6.95,5.37,-1.97,52

the anchor count, then per anchor its label ``ANk``, 16-bit id in hex, x, y, z [m] and the
distance [m], then optionally ``POS``, the tag position [m] and a 0-100 quality factor.

At high update rates lines arrive damaged (lost bytes, merged lines, noise). The parser is
strict: any field that does not have the documented form rejects the *whole line*, because a
lost byte shifts every field after it and salvaging single anchors would guess. Rejected lines
are counted by reason; see docs/pans.md for the exact rules.
"""

from __future__ import annotations

import logging
import re
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Callable, Iterator, Sequence

from app.errors import InputError, LinkError, ProtocolError
from app.link.transport import Link

log = logging.getLogger(__name__)

BAUDRATE = 115200
PROMPT = "dwm>"
#: Largest anchor count a ``DIST`` line may declare (PANS ranges with at most 4 anchors).
MAX_ANCHORS = 16
#: Distances above this are corruption, not radio range (DW1000 links reach about 300 m).
MAX_DISTANCE_M = 500.0

# PANS prints metres as integer millimetres divided by 1000 with exactly two decimals, ids as
# four hex digits: a truncated or shortened number no longer has that form.
_NUMBER = re.compile(r"-?\d{1,7}\.\d{2}")
_HEX_ID = re.compile(r"[0-9A-Fa-f]{4}")
_COUNT = re.compile(r"\d{1,3}")
_QUALITY = re.compile(r"\d{1,3}")
_PROMPTS = re.compile(r"^(?:dwm>[ \t]*)+")
_LINE_BREAK = re.compile(r"[\r\n]+")
# apg replies seen in public code: "apg: x:1000 y:2000 z:2500 qf:100" and the spaced
# variant "apg: x: 0 y: 0 z: 0 qf: 0"; "pqf" is the API guide's name of the same field.
_APG = re.compile(
    r"apg:\s*x:\s*(-?\d+)\s+y:\s*(-?\d+)\s+z:\s*(-?\d+)\s+p?qf:\s*(\d+)", re.IGNORECASE
)
_INT32 = 2**31


@dataclass(frozen=True)
class AnchorRange:
    """One anchor entry of a ``DIST`` line."""

    label: str  #: ``AN0``, ``AN1``, ... (position in the line)
    anchor_id: str  #: 16-bit id, four upper-case hex digits
    anchor_position_m: tuple[float, float, float]  #: as configured in the anchor [m]
    distance_m: float  #: tag-to-anchor distance as the tag measured it [m]


@dataclass(frozen=True)
class LecLine:
    """A well-formed ``DIST`` line."""

    anchors: tuple[AnchorRange, ...]
    tag_position_m: tuple[float, float, float] | None = None  #: None when POS is absent
    quality: int | None = None  #: position quality factor 0-100, None when POS is absent


@dataclass(frozen=True)
class StreamItem:
    """One line received while ``lec`` streamed: accepted (``line``) or rejected (``reason``)."""

    time_s: float  #: host clock, seconds since the stream started
    text: str
    line: LecLine | None = None
    reason: str | None = None


@dataclass(frozen=True)
class AnchorPosition:
    """Reply of ``apg``: the node's configured position [mm] and quality factor."""

    x_mm: int
    y_mm: int
    z_mm: int
    quality: int

    @property
    def position_m(self) -> tuple[float, float, float]:
        return (self.x_mm / 1000.0, self.y_mm / 1000.0, self.z_mm / 1000.0)


class LecLineError(ProtocolError):
    """A line that is not a well-formed ``DIST`` line; ``reason`` is a short stable text."""

    def __init__(self, reason: str, text: str) -> None:
        super().__init__(f"rejected lec line ({reason}): {text[:80]!r}")
        self.reason = reason
        self.text = text


@dataclass
class LecStats:
    """Counts of one stream: lines accepted, rejected, and rejections by reason."""

    accepted: int = 0
    rejected: int = 0
    reasons: Counter = field(default_factory=Counter)

    def summary(self) -> str:
        why = ", ".join(f"{n} {r}" for r, n in self.reasons.most_common())
        return f"{self.accepted} accepted, {self.rejected} rejected" + (f" ({why})" if why else "")


def strip_prompt(text: str) -> str:
    """The text without surrounding blanks and leading ``dwm>`` prompts."""
    return _PROMPTS.sub("", text.strip(" \t\r\n")).strip(" \t")


def _number(text: str, raw: str, what: str) -> float:
    if not _NUMBER.fullmatch(text):
        raise LecLineError(f"bad number in {what}", raw)
    return float(text)


def parse_lec_line(text: str, *, max_distance_m: float = MAX_DISTANCE_M) -> LecLine:
    """Parse one ``lec`` output line (a leading ``dwm>`` prompt is allowed).

    Raises
    ------
    LecLineError
        The line is not well formed; ``.reason`` says why. Nothing of it is kept.
    """
    body = strip_prompt(text)
    fields = body.split(",")
    if fields[0] != "DIST":
        raise LecLineError("not a DIST line", text)
    if len(fields) < 2 or not _COUNT.fullmatch(fields[1]):
        raise LecLineError("bad anchor count", text)
    count = int(fields[1])
    if count > MAX_ANCHORS:
        raise LecLineError("bad anchor count", text)
    rest = fields[2:]
    if "POS" in rest:
        cut = rest.index("POS")
        entries, pos = rest[:cut], rest[cut + 1:]
    else:
        entries, pos = rest, None
    if len(entries) % 6:
        raise LecLineError("truncated or malformed anchor entry", text)
    if len(entries) != 6 * count:
        raise LecLineError("anchor count does not match", text)
    anchors = []
    for k in range(count):
        label, anchor_id, x, y, z, d = entries[6 * k: 6 * k + 6]
        if label != f"AN{k}":
            raise LecLineError("bad anchor label", text)
        if not _HEX_ID.fullmatch(anchor_id):
            raise LecLineError("anchor id not 4 hex digits", text)
        xyz = tuple(_number(v, text, "anchor position") for v in (x, y, z))
        distance = _number(d, text, "distance")
        if d.startswith("-"):
            raise LecLineError("negative distance", text)
        if distance > max_distance_m:
            raise LecLineError("absurd distance", text)
        anchors.append(AnchorRange(label, anchor_id.upper(), xyz, distance))  # type: ignore[arg-type]
    if len({a.anchor_id for a in anchors}) != len(anchors):
        raise LecLineError("repeated anchor id", text)
    if pos is None:
        return LecLine(tuple(anchors))
    if len(pos) != 4:
        raise LecLineError("malformed POS block", text)
    tag = tuple(_number(v, text, "tag position") for v in pos[:3])
    if not _QUALITY.fullmatch(pos[3]) or int(pos[3]) > 100:
        raise LecLineError("bad quality factor", text)
    return LecLine(tuple(anchors), tag, int(pos[3]))  # type: ignore[arg-type]


def classify_line(
    text: str, *, echoes: Sequence[str] = (), max_distance_m: float = MAX_DISTANCE_M
) -> LecLine | LecLineError | None:
    """A received line during streaming: a LecLine, the error that rejects it, or None for
    shell text that is not data (blank lines, bare prompts, the echo of a command we sent)."""
    body = strip_prompt(text)
    if not body or body in echoes:
        return None
    try:
        return parse_lec_line(text, max_distance_m=max_distance_m)
    except LecLineError as exc:
        return exc


def parse_apg_reply(lines: Sequence[str]) -> AnchorPosition:
    """The position in the reply lines of ``apg`` (see the variants accepted above)."""
    for text in lines:
        m = _APG.search(text)
        if m:
            return AnchorPosition(*(int(g) for g in m.groups()))
    raise ProtocolError(f"no position in the reply to 'apg': {' | '.join(lines)[:120]!r}")


class LineBuffer:
    """Splits received bytes into lines (CR, LF or CRLF); keeps the unterminated tail."""

    def __init__(self, max_line: int = 4096) -> None:
        self.tail = ""
        self._max_line = max_line

    def feed(self, data: bytes) -> list[str]:
        # ASCII with replacement: a noise byte becomes U+FFFD, which no field accepts.
        parts = _LINE_BREAK.split(self.tail + data.decode("ascii", errors="replace"))
        self.tail = parts.pop()
        if len(self.tail) > self._max_line:  # garbage without line breaks: give it up as a line
            parts.append(self.tail)
            self.tail = ""
        return [p for p in parts if p]

    def at_prompt(self) -> bool:
        """The unterminated tail is, ends with or starts with a prompt."""
        tail = self.tail.strip(" \t")
        return tail.endswith(PROMPT) or tail.startswith(PROMPT)


def _prompted(text: str) -> bool:
    return text.lstrip(" \t").startswith(PROMPT)


def _preview(raw: bytes | bytearray, limit: int = 160) -> str:
    if not raw:
        return "nothing"
    tail = bytes(raw[-limit:])
    return f"{len(raw)} bytes, ending {tail!r}"


class PansSession:
    """A PANS shell over an open :class:`app.link.transport.Link`: the project's serial
    transport (``SerialLink(port, baudrate=BAUDRATE)``) or the simulated board's loopback.

    Parameters
    ----------
    link : the open link (its errors are LinkError with one line: a lost board is exit 3).
    name : port name used in messages (default: the link's).
    poll_s : how long one read waits for bytes [s].
    timeout_s : how long to wait for the prompt and for each command's reply.
    quiet_s : after a command, a prompt followed by this long without bytes counts as the
        end of the reply when the shell did not echo the command.
    settle_s : after the wake-up prompt, listen this long for a ``lec`` stream left running
        by an earlier session (a stream slower than one line per settle_s can be missed).
    clock : monotonic time source [s] (a fake in tests).
    """

    def __init__(self, link: Link, *, name: str | None = None, poll_s: float = 0.05,
                 timeout_s: float = 3.0, quiet_s: float = 0.3, settle_s: float = 0.5,
                 clock: Callable[[], float] = time.monotonic, max_distance_m: float = MAX_DISTANCE_M) -> None:
        self._link = link
        self.name = name or getattr(link, "name", None) or "the port"
        self.poll_s = poll_s
        self.timeout_s = timeout_s
        self.quiet_s = quiet_s
        self.settle_s = settle_s
        self._clock = clock
        self._buf = LineBuffer()
        self._rx_count = 0
        self.max_distance_m = max_distance_m
        self.streaming = False
        self.stats = LecStats()

    # -- bytes ----------------------------------------------------------------------------
    def _write(self, data: bytes) -> None:
        self._link.send(data)

    def _read(self, timeout_s: float | None = None) -> tuple[bytes, list[str]]:
        """Bytes that came within ``timeout_s`` (default poll_s) and the lines they end."""
        data = self._link.read(self.poll_s if timeout_s is None else timeout_s)
        self._rx_count += len(data)
        return data, self._buf.feed(data) if data else []

    # -- shell ----------------------------------------------------------------------------
    def wake(self) -> None:
        """Press Enter twice until the ``dwm>`` prompt shows; stops a stream left running.

        Raises LinkError naming what was received when no prompt comes within timeout_s.
        """
        self._link.discard_input()  # bytes from before we came are not an answer
        start = self._clock()
        received = bytearray()
        saw_stream = False
        next_nudge = start
        while True:
            now = self._clock()
            if now >= next_nudge:
                self._write(b"\r\r")  # two Enters within 1 s switch PANS to the shell
                next_nudge = now + 1.5
            data, lines = self._read()
            received += data
            saw_stream |= any(strip_prompt(t).startswith("DIST,") for t in lines)
            if self._buf.at_prompt() or any(_prompted(t) for t in lines):
                break
            if self._clock() - start >= self.timeout_s:
                raise LinkError(f"no '{PROMPT}' prompt from {self.name} within "
                                f"{self.timeout_s:g} s; received {_preview(received)}")
        settled = self._clock() + self.settle_s
        while not saw_stream and self._clock() < settled:
            saw_stream = any(strip_prompt(t).startswith("DIST,") for t in self._read()[1])
        if saw_stream:
            log.info("%s was streaming lec lines; stopping that stream", self.name)
            self.streaming = True
            self._stop_stream()

    def _exchange(self, cmd: str, timeout_s: float | None = None) -> list[str]:
        """Send a command line; the lines received until the next prompt (echo removed)."""
        limit = self.timeout_s if timeout_s is None else timeout_s
        lines: list[str] = []
        while True:  # what came before the send
            data, new = self._read(0.0)
            lines += new
            if not data:
                break
        rx_before = self._rx_count
        self._write(cmd.encode("ascii") + b"\r")
        start = last_rx = self._clock()
        echoed = prompted = False
        received = bytearray()
        while True:
            data, new = self._read()
            now = self._clock()
            if data:
                last_rx = now
                received += data
            for text in new:
                if not echoed and strip_prompt(text) == cmd:
                    echoed = True
                    continue
                # a prompt that starts a line after the echo: the reply is complete (a data
                # line can follow on the same line, as lec's first line does)
                prompted |= echoed and _prompted(text)
                lines.append(text)
            if echoed and (prompted or self._buf.at_prompt()):
                return lines
            if (not echoed and self._buf.at_prompt() and self._rx_count > rx_before
                    and now - last_rx >= self.quiet_s):
                return lines
            if now - start >= limit:
                raise LinkError(f"no reply to '{cmd}' from {self.name} within {limit:g} s; "
                                f"received {_preview(received)}")

    def command(self, cmd: str, *, timeout_s: float | None = None) -> list[str]:
        """Run a shell command (not ``lec``: use :meth:`stream`); its reply lines."""
        if self.streaming:
            raise LinkError("a lec stream is running; stop it before sending commands")
        return [t for t in self._exchange(cmd, timeout_s) if strip_prompt(t)]

    def set_anchor_position(self, x_mm: int, y_mm: int, z_mm: int) -> None:
        """``aps``: store the node's position [mm]; the board answers ``aps: ok``."""
        values = (x_mm, y_mm, z_mm)
        if not all(isinstance(v, int) and -_INT32 <= v < _INT32 for v in values):
            raise InputError(f"aps takes three whole millimetre values, got {values}")
        cmd = "aps {} {} {}".format(*values)
        reply = self.command(cmd)
        if not any(strip_prompt(t).lower() == "aps: ok" for t in reply):
            raise ProtocolError(f"{self.name} refused '{cmd}': {' | '.join(reply)[:120]!r}")

    def anchor_position(self) -> AnchorPosition:
        """``apg``: the node's configured position."""
        return parse_apg_reply(self.command("apg"))

    # -- lec stream -----------------------------------------------------------------------
    def _item(self, text: str, t0: float) -> StreamItem | None:
        got = classify_line(text, echoes=("lec",), max_distance_m=self.max_distance_m)
        if got is None:
            return None
        t = self._clock() - t0
        if isinstance(got, LecLine):
            self.stats.accepted += 1
            return StreamItem(t, text, line=got)
        self.stats.rejected += 1
        self.stats.reasons[got.reason] += 1
        log.debug("%s", got)
        return StreamItem(t, text, reason=got.reason)

    def _stop_stream(self) -> list[str]:
        """Toggle ``lec`` off; the lines that arrived before the prompt came back."""
        try:
            lines = self._exchange("lec")
        finally:
            self.streaming = False
        return lines

    def stream(self, duration_s: float, *, should_stop: Callable[[], bool] | None = None,
               ) -> Iterator[StreamItem]:
        """Start ``lec``, yield every line received for duration_s (or until should_stop()),
        then stop it and yield the lines that were still on their way. Counts in ``stats``."""
        if self.streaming:
            raise LinkError("a lec stream is already running")
        first = self._exchange("lec")
        self.streaming = True
        t0 = self._clock()
        try:
            for text in first:  # a fast board's first line can come with the prompt
                item = self._item(text, t0)
                if item:
                    yield item
            while self._clock() - t0 < duration_s and not (should_stop and should_stop()):
                for text in self._read()[1]:
                    item = self._item(text, t0)
                    if item:
                        yield item
            rest = self._stop_stream()
            for text in rest:
                item = self._item(text, t0)
                if item:
                    yield item
        finally:
            if self.streaming:  # the consumer gave up early: leave the board quiet anyway
                self._stop_stream()
