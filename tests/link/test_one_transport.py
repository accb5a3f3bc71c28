"""The link layer opens serial ports in one place and pseudo-terminals in another.

Every byte stream of the tool (the devices' SLIP frames, the PANS text shell) goes through
app.link.transport's Link; every simulated port (the simulated devices, the PANS board) is a
raw pty from app.link.sim.ptyport. A second opener would drift from the first (exclusive
access, error lines, timeouts), as PANS's own copies did.
"""

from __future__ import annotations

import re
from pathlib import Path

import app

APP = Path(app.__file__).parent


def _files_calling(pattern: str) -> set[str]:
    rx = re.compile(pattern)
    return {str(p.relative_to(APP)) for p in APP.rglob("*.py") if rx.search(p.read_text(encoding="utf-8"))}


def test_only_the_transport_opens_serial_ports():
    assert _files_calling(r"serial_for_url\(|serial\.Serial\(") == {"link/transport.py"}


def test_only_the_simulators_pty_module_makes_pseudo_terminals():
    assert _files_calling(r"os\.openpty\(|pty\.openpty\(") == {"link/sim/ptyport.py"}
