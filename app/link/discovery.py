"""Which serial ports are likely UWB devices, and why.

USB ids from dw1000-facts.md: DWM1001-DEV / MDEK1001 enumerate as a SEGGER J-Link CDC port
(VID 0x1366), EVB1000 / TREK1000 as an STMicroelectronics virtual COM port (0x0483:0x5740).
Typed paths and pyserial URLs are accepted as the technician gives them; a simulator ports
file (``ID PATH`` lines, as ``uwbc simulate --ports-file`` writes) names its ports.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from app.core.files.ids import check_id
from app.core.files.textfiles import read_text
from app.errors import InputError
from app.link.transport import is_url

#: (vid, pid or None for any, what it is).
KNOWN_USB_IDS: tuple[tuple[int, int | None, str], ...] = (
    (0x1366, None, "SEGGER J-Link CDC (DWM1001-DEV / MDEK1001)"),
    (0x0483, 0x5740, "STMicroelectronics virtual COM port (EVB1000 / TREK1000)"),
)


@dataclass(frozen=True)
class Candidate:
    """A port worth trying, with the reason it was chosen."""

    path: str
    reason: str
    device_id: str = ""
    vid: int | None = None
    pid: int | None = None
    description: str = ""


def usb_reason(vid: int | None, pid: int | None) -> str | None:
    """Why a USB id looks like a UWB board, or None."""
    if vid is None:
        return None
    for kvid, kpid, what in KNOWN_USB_IDS:
        if vid == kvid and (kpid is None or pid == kpid):
            return f"USB {vid:04X}:{pid or 0:04X}: {what}"
    return None


def scan_ports(comports=None) -> list[Candidate]:
    """Ports of the system whose USB id is a known UWB board (pyserial's list_ports)."""
    if comports is None:
        from serial.tools import list_ports

        comports = list_ports.comports()
    found = []
    for p in comports:
        reason = usb_reason(getattr(p, "vid", None), getattr(p, "pid", None))
        if reason:
            found.append(Candidate(p.device, reason, vid=p.vid, pid=p.pid,
                                   description=getattr(p, "description", "") or ""))
    return sorted(found, key=lambda c: c.path)


def _shown(text: str) -> str:
    r = repr(text)
    return r if len(r) <= 60 else r[:57] + "..."


def read_ports_file(path: str | os.PathLike[str]) -> list[Candidate]:
    """``ID PATH`` lines (blank lines and ``#`` comments allowed)."""
    p = Path(path)
    lines = read_text(p, "ports file", max_bytes=1 << 20).splitlines()
    out = []
    for n, line in enumerate(lines, 1):
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        parts = text.split(None, 1)
        if len(parts) != 2:
            raise InputError(f"{p}: line {n}: expected 'ID PATH', got {_shown(text)}")
        check_id(parts[0], f"{p}: line {n}, column 1")
        path_text = parts[1].strip()
        if any(ord(c) < 0x20 or c == "\x7f" for c in path_text):
            raise InputError(f"{p}: line {n}, column 2: {_shown(path_text)} is not a port path")
        out.append(Candidate(path_text, f"ports file {p.name}", device_id=parts[0]))
    return out


def typed_port(name: str) -> Candidate:
    """A port the technician typed: a URL or a path (opening it tells whether it works)."""
    if not name or not name.strip():
        raise InputError("an empty port name: give a device path or a URL like socket://host:port")
    if is_url(name):
        return Candidate(name, "URL")
    if os.path.exists(name):
        return Candidate(name, "typed path")
    return Candidate(name, "typed path (not present now)")


def candidate_ports(typed=(), ports_file=None, comports=None, scan: bool = True) -> list[Candidate]:
    """Typed ports first, then a ports file, then scanned USB ports; each path once."""
    out: list[Candidate] = [typed_port(t) for t in typed]
    if ports_file is not None:
        out += read_ports_file(ports_file)
    if scan:
        out += scan_ports(comports)
    seen, unique = set(), []
    for c in out:
        key = c.path if is_url(c.path) else os.path.realpath(c.path)
        if key not in seen:
            seen.add(key)
            unique.append(c)
    return unique
