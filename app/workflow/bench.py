"""The bench step: every device out of the box, plugged in one at a time before it is mounted.

For each device the technician plugs in, the laptop asks who it is (EUI-64, board, firmware),
gives it its label (the site id), role and the site's UWB configuration, makes it blink and
beep (``Identify``: the technician writes "A7" on that box), and looks it up in or adds it
to the calibration database. The device is then unplugged and mounted where it stays
radio-only. Functions here are called by the commissioning (``uwbc commission``) and by the
wizard's step controllers; ``plug`` / ``unplug`` are the technician's hands (on a simulated
site the simulator's control channel, on a real site a prompt).
"""

from __future__ import annotations

import logging
import queue
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from app.core.site.layout import UwbConfig
from app.errors import LinkError
from app.link import protocol as P
from app.link.reader import PortReader
from app.workflow.station import Identity, client, config_key

log = logging.getLogger(__name__)

#: How long the technician waits for a plugged device's port to appear [s].
PORT_APPEAR_S = 5.0
#: Blink and beep this long [s].
IDENTIFY_S = 3


@dataclass(frozen=True)
class BenchResult:
    """One device after the bench: its identity as it now answers, what was changed."""

    identity: Identity
    changed: tuple[str, ...]
    known_delay: bool


def _wait_port(path: str, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while not Path(path).exists():
        if time.monotonic() > deadline:
            raise LinkError(f"{path}: the device's port did not appear within {timeout_s:g} s; "
                            "check the cable (a charge-only cable has no data lines)")
        time.sleep(0.05)


def prepare(path: str, label: str, role: P.Role, config: UwbConfig, *,
            identify_s: int = IDENTIFY_S, monitor: P.Monitor | None = None) -> tuple[P.Info, tuple[str, ...]]:
    """Identify the device on ``path`` and set label, role, configuration (only what
    differs); blink it. Returns its Info after the changes and the names of what changed."""
    _wait_port(path, PORT_APPEAR_S)
    q: queue.Queue = queue.Queue(100_000)
    reader = PortReader(path, q)
    reader.open()
    reader.start()
    changed = []
    try:
        dev = client(reader)
        info = dev.get_info()
        if info.label != label:
            dev.set_label(label)
            changed.append(f"label {info.label or '(none)'} -> {label}")
        if P.Role(info.role) != role:
            dev.set_role(role)
            changed.append(f"role -> {role.name.lower()}")
        if config_key(info.config) != config_key(config) or info.config.tx_power_db != config.tx_power_db:
            dev.set_config(config)
            changed.append(f"configuration -> {config_key(config)}")
        if monitor is not None:
            dev.set_monitor(monitor)
        dev.identify(identify_s)
        info = dev.get_info()
    finally:
        reader.stop()
    return info, tuple(changed)


def run_bench(devices: list[tuple[str, str]], config: UwbConfig, *, plug: Callable[[str], str],
              unplug: Callable[[str], None], store=None,
              say: Callable[[str], None] = lambda text: None) -> list[BenchResult]:
    """Every (device id, site role) through the bench, one at a time.

    ``plug(id)`` returns the port path of the device just plugged in; ``unplug(id)`` takes it
    away again. With ``store``, each device is added to (or updated in) the calibration
    database and ``known_delay`` says whether it already has a hardware delay for ``config``.
    """
    from app.workflow.station import remember_devices

    out = []
    key = config_key(config)
    for dev_id, role in devices:
        path = plug(dev_id)
        try:
            info, changed = prepare(path, dev_id, P.Role.from_site(role), config)
        finally:
            unplug(dev_id)
        ident = Identity(f"bench:{dev_id}", info)
        known = False
        if store is not None:
            remember_devices(store, [ident])
            known = store.current_calibration(info.eui64, key).hw_delay is not None
        say(f"bench: {dev_id:<5} EUI {info.eui64}  {info.board}  {info.firmware}"
            + (f"  ({'; '.join(changed)})" if changed else "") + "  identified (blinking)"
            + ("  (calibrated before)" if known else ""))
        out.append(BenchResult(ident, changed, known))
    return out
