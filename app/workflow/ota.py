"""Positions and calibrations written over the air into the radio-only devices, verified.

After the solve every anchor's position (and every device's calibration record) goes through
the gateway to the device itself, is acknowledged, read back and compared; a mismatch is
written again (up to ``rounds`` times), a device that never answers is named. Nothing is
skipped silently: every device gets one :class:`DeviceWrite`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Callable, Sequence

from app.errors import LinkError
from app.link import protocol as P
from app.link.overair import RelayedDevice, relay_client

log = logging.getLogger(__name__)

ROUNDS = 3


@dataclass(frozen=True)
class Target:
    """What one device should hold: its position [m] (None: not an anchor) and record."""

    id: str
    short_addr: int
    position_m: tuple | None
    record: P.CalibrationRecord | None


@dataclass(frozen=True)
class DeviceWrite:
    """The outcome for one device."""

    id: str
    ok: bool
    message: str
    rounds: int
    retries: int
    position_mm: tuple | None = None

    def text(self) -> str:
        return f"{self.id:<6} {'ok  ' if self.ok else 'FAIL'} {self.message}"


def _same_record(a: P.CalibrationRecord | None, b: P.CalibrationRecord | None) -> bool:
    return a is not None and b is not None and a.pack() == b.pack()  # float32 on both sides


def write_one(dev: RelayedDevice, t: Target, rounds: int = ROUNDS) -> DeviceWrite:
    """Write, read back and compare one device's position and record."""
    why = ""
    for k in range(1, rounds + 1):
        try:
            pos = None
            if t.position_m is not None:
                pos = dev.write_position(t.position_m)
                back = dev.read_position()
                if back != pos:
                    why = f"position read back {back} mm, written {pos} mm"
                    continue
            if t.record is not None:
                dev.write_calibration(t.record)
                got = dev.read_calibration(t.record.channel, t.record.prf_mhz)
                if not _same_record(got, t.record):
                    why = "calibration record read back differs from what was written"
                    continue
        except LinkError as exc:
            return DeviceWrite(t.id, False, str(exc), k, dev.retried)
        what = " and ".join(w for w, on in (("position", t.position_m is not None),
                                              ("calibration", t.record is not None)) if on)
        retried = f", {dev.retried} retries over the air" if dev.retried else ""
        return DeviceWrite(t.id, True, f"{what} written and read back equal{retried}", k, dev.retried, pos)
    return DeviceWrite(t.id, False, f"{t.id}: {why} after {rounds} rounds", rounds, dev.retried)


def write_devices(reader, targets: Sequence[Target], *, gateway: str = "the gateway",
                  rounds: int = ROUNDS, say: Callable[[DeviceWrite], None] = lambda w: None,
                  **relay_kw) -> list[DeviceWrite]:
    """Every target through the gateway on ``reader``; one DeviceWrite each, in order."""
    out = []
    client = relay_client(reader, **relay_kw)
    for t in targets:
        w = write_one(RelayedDevice(client, t.short_addr, t.id, gateway), t, rounds)
        log.info("over the air: %s", w.text())
        say(w)
        out.append(w)
    return out
