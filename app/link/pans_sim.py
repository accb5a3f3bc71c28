"""A simulated DWM1001 tag running the stock PANS shell, for tests and demos.

:class:`PansBoard` is the board without any I/O: bytes in (``feed``), bytes out
(``take_output``), driven by a clock passed in. It starts in the binary API mode, enters the
shell on two Enters within a second, echoes each command line, answers ``lec`` / ``aps`` /
``apg`` and streams ``lec`` lines for a tag that dwells at each point of a path. Line k of a
stream shows the tag at stream time (k + 1) / rate_hz whatever the host load, so its content
is reproducible from the seed; lines due while the host was busy come out in a burst.

Corruption imitates a UART that loses bytes at high rates: a line cut short, a few bytes
lost in the middle, noise bytes (control and 8-bit bytes), two lines merged by a lost line
break, a wrong anchor count, a mangled number or id. The board checks each corrupted line
against the documented format itself (:func:`wellformed`, a regular expression independent
of the parser in app.link.pans) and counts it as detectable when it breaks the format. A
corruption that keeps the format but changes a distance, id or position cannot be caught by
any parser; the board draws another one instead (a harmless one, e.g. a lost ``POS`` block,
is kept and counted as such).

Serve it with :class:`app.link.sim.ptyport.PtyServer` (the simulator's pseudo-terminal in
raw mode; ``.path`` opens like a serial port) or :class:`LoopbackLink` (an in-process
:class:`app.link.transport.Link`, like ``loop://``, optionally on a virtual clock). ``python -m app.link.pans_sim`` serves the demo
site's tag path on a pseudo-terminal.
"""

from __future__ import annotations

import argparse
import json
import logging
import re
import threading
import time
import zlib
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from app.errors import LinkError
from app.link.sim.ptyport import PtyServer
from app.link.transport import Link

log = logging.getLogger(__name__)

CORRUPTIONS = ("truncate", "drop", "noise", "merge", "count", "number", "id")
#: Noise bytes: control and 8-bit bytes, never CR/LF (those would make two lines of one).
NOISE_BYTES = bytes(b for b in range(256) if (b < 0x20 or b >= 0x7F) and b not in (10, 13))
BANNER = ("DWM1001 TWR Real Time Location System (simulated)", "", "Help      :  ? or help", "")

_N = r"-?\d{1,7}\.\d{2}"
_D = r"\d{1,7}\.\d{2}"
_ENTRY = rf"AN(\d+),([0-9A-Fa-f]{{4}}),({_N}),({_N}),({_N}),({_D})"
_LINE = re.compile(rf"DIST,(?P<n>\d{{1,3}})(?P<entries>(?:,{_ENTRY.replace('(', '(?:')})*)"
                   rf"(?:,POS,(?P<x>{_N}),(?P<y>{_N}),(?P<z>{_N}),(?P<qf>\d{{1,3}}))?")


def wellformed(text: str, max_distance_m: float = 500.0, max_anchors: int = 16):
    """The content of a line if it has the documented ``lec`` form, else None.

    Returns (entries, tag) with entries a tuple of (id, x, y, z, d) and tag (x, y, z) or None.
    """
    m = _LINE.fullmatch(text)
    if not m:
        return None
    entries = re.findall(_ENTRY, m["entries"])
    count = int(m["n"])
    if count != len(entries) or count > max_anchors:
        return None
    if [int(e[0]) for e in entries] != list(range(count)):
        return None
    if len({e[1].upper() for e in entries}) != count:
        return None
    if any(float(e[5]) > max_distance_m for e in entries):
        return None
    if m["qf"] is not None and int(m["qf"]) > 100:
        return None
    out = tuple((e[1].upper(), *map(float, e[2:6])) for e in entries)
    tag = tuple(float(m[k]) for k in "xyz") if m["x"] is not None else None
    return out, tag


@dataclass(frozen=True)
class EmittedLine:
    """What the board sent as one line of a stream, and the truth behind it."""

    index: int  #: line number within the stream (merged lines: the first)
    time_s: float  #: stream time the line describes [s]
    text: str  #: as sent, without the line break
    status: str  #: "intact", "detectable" (breaks the format) or "harmless"
    kind: str | None  #: corruption applied, or None
    true_distances_m: dict  #: anchor id -> geometric distance [m] at time_s
    true_tag_m: tuple[float, float, float]


def pans_id(device_id: str) -> str:
    """The 4-hex-digit PANS id of a site device: itself if it is one, else a stable hash."""
    if re.fullmatch(r"[0-9A-Fa-f]{4}", device_id):
        return device_id.upper()
    return f"{zlib.crc32(device_id.encode()) & 0xFFFF:04X}"


class PansBoard:
    """A PANS tag: the shell and the ``lec`` stream, without I/O.

    Parameters
    ----------
    anchors : (id, (x, y, z) [m]) pairs; ids become PANS ids with :func:`pans_id`.
    tag_path : points (n, 3) [m]; the tag rests dwell_s at each, then moves in move_s.
    rate_hz : lec lines per second. noise_m: range noise sigma [m]; pos_noise_m: of POS.
    corrupt_fraction : probability that a line is corrupted, kinds from ``corruptions``.
    report_position : print POS (the location engine is on) when >= 3 anchors are seen.
    max_anchors, radio_range_m : the nearest anchors within range are in each line.
    shell : False for a board that never opens the shell (it answers with API error frames).
    silent : never sends anything.
    """

    def __init__(self, anchors: Sequence[tuple[str, Sequence[float]]],
                 tag_path: Sequence[Sequence[float]], *, dwell_s: float = 2.0,
                 move_s: float = 1.0, rate_hz: float = 10.0, noise_m: float = 0.03,
                 pos_noise_m: float = 0.05, corrupt_fraction: float = 0.0,
                 corruptions: Sequence[str] = CORRUPTIONS, report_position: bool = True,
                 max_anchors: int = 4, radio_range_m: float = 60.0, seed: int = 0,
                 shell: bool = True, silent: bool = False, in_shell: bool = False) -> None:
        bad = set(corruptions) - set(CORRUPTIONS)
        if bad or rate_hz <= 0 or not tag_path:
            raise ValueError(f"bad simulator settings: corruptions {sorted(bad)}, rate {rate_hz}")
        self.anchor_ids = [pans_id(a) for a, _ in anchors]
        self.anchor_positions_m = np.array([p for _, p in anchors], dtype=float).reshape(-1, 3)
        self.path_m = np.array(tag_path, dtype=float).reshape(-1, 3)
        self.dwell_s, self.move_s, self.rate_hz = dwell_s, move_s, rate_hz
        self.noise_m, self.pos_noise_m = noise_m, pos_noise_m
        self.corrupt_fraction, self.corruptions = corrupt_fraction, tuple(corruptions)
        self.report_position, self.max_anchors = report_position, max_anchors
        self.radio_range_m = radio_range_m
        self.shell, self.silent = shell, silent
        self._rng = np.random.default_rng(seed)
        self._in_shell = in_shell
        self._last_cr: float | None = None
        self._cmdline = bytearray()
        self._out = bytearray()
        self._lock = threading.Lock()
        self._stream_t0: float | None = None
        self._k = 0
        self.position_mm = (0, 0, 0)
        self.position_qf = 0
        self.records: list[EmittedLine] = []

    # -- truth ---------------------------------------------------------------------------
    def tag_position(self, t_s: float) -> np.ndarray:
        """True tag position [m] at stream time t_s."""
        leg = self.dwell_s + self.move_s
        i = int(t_s // leg) if leg > 0 else len(self.path_m)
        if i >= len(self.path_m) - 1:
            return self.path_m[-1].copy()
        u = t_s - i * leg
        if u < self.dwell_s:
            return self.path_m[i].copy()
        frac = (u - self.dwell_s) / self.move_s
        return self.path_m[i] + frac * (self.path_m[i + 1] - self.path_m[i])

    @property
    def in_shell(self) -> bool:
        return self._in_shell

    @property
    def streaming(self) -> bool:
        return self._stream_t0 is not None

    def count(self, status: str) -> int:
        """Number of stream lines sent with this status."""
        return sum(r.status == status for r in self.records)

    # -- bytes in / out ------------------------------------------------------------------
    def feed(self, data: bytes, now_s: float) -> None:
        """Bytes from the host at time now_s."""
        with self._lock:
            self._emit_due(now_s)
            if self.silent:
                return
            for b in data:
                if not self._in_shell:
                    self._api_byte(b, now_s)
                elif b == 13:
                    self._run(self._cmdline.decode("ascii", "replace").strip(), now_s)
                    self._cmdline.clear()
                elif b in (8, 127):
                    del self._cmdline[-1:]
                elif b != 10:
                    self._cmdline.append(b)

    def take_output(self, now_s: float) -> bytes:
        """Everything the board has sent up to now_s (stream lines that are due included)."""
        with self._lock:
            self._emit_due(now_s)
            out = bytes(self._out)
            self._out.clear()
            return out

    def next_due_s(self) -> float | None:
        """Host time of the next stream line, None when not streaming."""
        t0 = self._stream_t0
        return None if t0 is None else t0 + (self._k + 1) / self.rate_hz

    def _say(self, *lines: str, prompt: bool = True) -> None:
        for text in lines:
            self._out += text.encode("ascii") + b"\r\n"
        if prompt:
            self._out += b"dwm> "

    def _api_byte(self, b: int, now_s: float) -> None:
        if not self.shell:
            self._out += b"\x40\x01\x01"  # API mode: "unknown command" error frame
            return
        if b != 13:
            return
        if self._last_cr is not None and now_s - self._last_cr <= 1.0:
            self._in_shell = True
            self._say("", *BANNER)
        else:
            self._last_cr = now_s

    def _run(self, cmd: str, now_s: float) -> None:
        self._say(cmd, prompt=False)  # the shell echoes the command line
        words = cmd.split()
        if not words:
            self._say()
        elif words[0] == "lec" and len(words) == 1:
            self._stream_t0, self._k = (None, 0) if self.streaming else (now_s, 0)
            self._say()
        elif words[0] == "aps":
            try:
                xyz = tuple(int(w) for w in words[1:])
            except ValueError:
                xyz = ()
            if len(xyz) != 3:
                self._say("aps: invalid parameter")
                return
            self.position_mm, self.position_qf = xyz, 100
            self._say("aps: ok")
        elif words[0] == "apg":
            x, y, z = self.position_mm
            self._say(f"apg: x:{x} y:{y} z:{z} qf:{self.position_qf}")
        else:
            self._say(f"{words[0]}: unknown command")

    # -- stream lines --------------------------------------------------------------------
    def _emit_due(self, now_s: float) -> None:
        while self._stream_t0 is not None and self.next_due_s() <= now_s:  # type: ignore[operator]
            self._emit_one()

    def _render(self, k: int):
        t = (k + 1) / self.rate_hz
        tag = self.tag_position(t)
        true_d = np.linalg.norm(self.anchor_positions_m - tag, axis=1)
        near = [i for i in np.argsort(true_d, kind="stable") if true_d[i] <= self.radio_range_m]
        seen = sorted(near[: self.max_anchors])
        parts = [f"DIST,{len(seen)}"]
        for k_label, i in enumerate(seen):
            d = max(0.0, true_d[i] + self._rng.normal(0.0, self.noise_m))
            x, y, z = self.anchor_positions_m[i]
            parts.append(f"AN{k_label},{self.anchor_ids[i]},{x:.2f},{y:.2f},{z:.2f},{d:.2f}")
        if self.report_position and len(seen) >= 3:
            px, py, pz = tag + self._rng.normal(0.0, self.pos_noise_m, 3)
            parts.append(f"POS,{px:.2f},{py:.2f},{pz:.2f},{int(self._rng.integers(40, 101))}")
        truth = {self.anchor_ids[i]: float(true_d[i]) for i in seen}
        return ",".join(parts), t, truth, tuple(float(v) for v in tag)

    def _emit_one(self) -> None:
        text, t, truth, tag = self._render(self._k)
        index = self._k
        self._k += 1
        status, kind = "intact", None
        if self.corruptions and self._rng.random() < self.corrupt_fraction:
            kind = str(self._rng.choice(self.corruptions))
            nxt = None
            if kind == "merge":
                nxt = self._render(self._k)[0]
                self._k += 1
            text, status = self._corrupt(text, kind, nxt)
        self.records.append(EmittedLine(index, t, text, status, kind, truth, tag))
        # corruption never touches a prompt that precedes the first line (it is shell text)
        self._out += text.encode("latin-1") + b"\r\n"

    def _corrupt(self, text: str, kind: str, nxt: str | None) -> tuple[str, str]:
        original = wellformed(text)
        for _ in range(50):
            bad = self._mangle(text, kind, nxt)
            got = wellformed(bad)
            if got is None:
                return bad, "detectable"
            entries, tag = got
            # still well formed: keep it only if no distance, id or position changed
            if entries == original[0] and tag in (original[1], None):
                return bad, "harmless"
        return text, "intact"

    def _mangle(self, text: str, kind: str, nxt: str | None) -> str:
        r = self._rng
        n = len(text)
        if kind == "truncate":
            return text[: int(r.integers(1, n))]
        if kind == "drop":
            i = int(r.integers(0, n - 1))
            return text[:i] + text[i + int(r.integers(1, min(8, n - i) + 1)):] or text[:1]
        if kind == "noise":
            chars = list(text)
            for _ in range(int(r.integers(1, 4))):
                chars[int(r.integers(0, n))] = chr(NOISE_BYTES[int(r.integers(len(NOISE_BYTES)))])
            return "".join(chars)
        if kind == "merge":
            return text[: int(r.integers(1, n))] + (nxt or text)
        fields = text.split(",")
        if kind == "count":
            fields[1] = str(int(fields[1]) + int(r.choice([-2, -1, 1, 2, 10])))
            return ",".join(fields)
        if kind == "id" and int(fields[1]) > 0:
            j = 3 + 6 * int(r.integers(0, int(fields[1])))
            pos = int(r.integers(0, 4))
            fields[j] = fields[j][:pos] + str(r.choice(list("GHKXZ"))) + fields[j][pos + 1:]
            return ",".join(fields)
        numeric = [i for i, f in enumerate(fields) if re.fullmatch(_N, f)]
        if not numeric:
            return text[:-1] or "D"
        i = int(r.choice(numeric))
        v = fields[i]
        fields[i] = str(r.choice([v + "0", v[:-1], "-" + v.lstrip("-") + "1", v.replace(".", ""),
                                  "nan", "", "9999999.99", v.replace(".", ".."), "1e3"]))
        return ",".join(fields)


class LoopbackLink(Link):
    """An in-process :class:`app.link.transport.Link` wired to a board (like ``loop://``).

    With ``clock=None`` it runs on a virtual clock that a read without data advances by its
    timeout (or to the next stream line): sessions run instantly and deterministically.
    Pass ``time.monotonic`` for real time. ``.clock`` is the clock to give the session.
    """

    def __init__(self, board: PansBoard, *, clock: Callable[[], float] | None = None,
                 name: str = "pans-sim://loopback") -> None:
        self.board, self.name = board, name
        self._virtual = clock is None
        self._now = 0.0
        self.clock: Callable[[], float] = (lambda: self._now) if clock is None else clock
        self._open = True

    def open(self) -> None:
        self._open = True

    def close(self) -> None:
        self._open = False

    @property
    def is_open(self) -> bool:
        return self._open

    def send(self, data: bytes) -> None:
        if not self._open:
            raise LinkError(f"{self.name}: port is not open")
        self.board.feed(bytes(data), self.clock())

    def read(self, timeout: float) -> bytes:
        if not self._open:
            raise LinkError(f"{self.name}: port is not open")
        out = self.board.take_output(self.clock())
        if out or timeout <= 0:
            return out
        now = self.clock()
        due = self.board.next_due_s()
        wait = timeout if due is None else min(timeout, max(0.0, due - now))
        if self._virtual:
            self._now = now + wait
        else:
            time.sleep(wait)
        return self.board.take_output(self.clock())


def board_from_site(site_path: str, **kw) -> PansBoard:
    """A board for the anchors and tag path of a site JSON (INTERFACES "Site")."""
    with open(site_path, encoding="utf-8") as fh:
        site = json.load(fh)
    anchors = [(d["id"], d["position"]) for d in site["devices"] if d.get("role") == "anchor"]
    kw.setdefault("noise_m", float(site.get("range_noise_m", 0.03)))
    kw.setdefault("seed", int(site.get("seed", 0)))
    return PansBoard(anchors, site["tag_path"], **kw)


def main(argv: list[str] | None = None) -> int:
    """Serve the demo site's tag on a pseudo-terminal until interrupted."""
    from app.resources import DEMO_SITE

    p = argparse.ArgumentParser(prog="python -m app.link.pans_sim", description=main.__doc__)
    p.add_argument("--site", default=str(DEMO_SITE), help="site JSON (default: the demo site)")
    p.add_argument("--rate", type=float, default=10.0, help="lec lines per second")
    p.add_argument("--corrupt", type=float, default=0.0, help="fraction of corrupted lines")
    args = p.parse_args(argv)
    board = board_from_site(args.site, rate_hz=args.rate, corrupt_fraction=args.corrupt)
    with PtyServer(board) as server:
        print(server.path, flush=True)
        try:
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            pass
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
