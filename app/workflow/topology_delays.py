"""Per-device range offsets of ``uwbc solve --device-offsets`` kept in the calibration
database as hardware-delay estimates of method "topology" (``--store-offsets``).

A device's offset o [m] (every range it takes part in is o longer) is the hardware delay
X = 2 o / c [ns] (app.core.topology.offsets.offset_to_delay_ns; paper eq. 9-11). Only devices
whose offset is identifiable one by one are stored, with their std. The ranges name devices
by their short id (A1, T1; a tag stop T1@3 belongs to T1): the database finds the device by
that short id or label, or by its EUI-64 when the id is one. A measured delay in force is
never displaced by a topology estimate (app.store.calibrations.method_rank): the estimate
then goes to the history, and the line says so.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

from app.core.topology.offsets import OffsetEstimate, delay_estimates
from app.errors import InputError
from app.store.values import normalize_eui64

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class StoreLine:
    """What happened to one device: ``status`` is ``in force``, ``history`` (a measured
    delay stays in force), ``not stored``; ``text`` the line for the user."""

    device_id: str
    status: str
    text: str


def _find(store, device_id: str):
    """The database device of a ranges id, or (None, reason)."""
    try:
        eui = normalize_eui64(device_id)
    except (InputError, ValueError):
        eui = None
    if eui is not None:
        dev = store.device(eui)
        if dev is not None:
            return dev, ""
    found = store.find_devices(device_id)
    if len(found) == 1:
        return found[0], ""
    if not found:
        return None, f"no device {device_id} in {store.path} (record it, or import its record, first)"
    return None, (f"{len(found)} devices are named {device_id} in {store.path} "
                  f"({', '.join(d.eui64 for d in found)}): not stored")


def store_offsets(store, est: OffsetEstimate, *, site: str | None = None,
                  measured_at: float | None = None) -> list[StoreLine]:
    """Store the identifiable offsets of ``est`` as topology hardware delays; one line per
    device (the unidentifiable ones are named as not stored)."""
    when = time.time() if measured_at is None else measured_at
    lines = []
    for d in est.not_identifiable:
        lines.append(StoreLine(d, "not stored", f"{d}: offset not identifiable one by one "
                                                "(only link sums are): not stored"))
    for e in delay_estimates(est):
        dev, why = _find(store, e.device_id)
        if dev is None:
            lines.append(StoreLine(e.device_id, "not stored", f"{e.device_id}: {why}"))
            continue
        if not dev.uwb_config:
            lines.append(StoreLine(e.device_id, "not stored", f"{e.device_id}: the database "
                                   f"knows no UWB configuration of {dev.eui64}: not stored"))
            continue
        out = store.record_topology_delay(dev.eui64, dev.uwb_config, e.delay_ns, e.std_ns,
                                          site=site, measured_at=when)
        value = f"{e.delay_ns:+.3f} +- {e.std_ns:.3f} ns"
        if out.in_force:
            lines.append(StoreLine(e.device_id, "in force", f"{e.device_id} ({dev.eui64}, "
                                   f"{dev.uwb_config}): hardware delay {value} (topology) "
                                   "stored, in force"))
        else:
            k = out.kept
            kept = (f"{k.delay_ns:+.3f} +- {'?' if k.std_ns is None else f'{k.std_ns:.3f}'} ns "
                    f"({k.method or 'no method'}, measured {k.measured_at[:19].replace('T', ' ')})"
                    if k is not None else "the record in force")
            why = ("a newer record of lower rank" if k is not None and k.method != out.record.method
                   else "an older estimate")
            lines.append(StoreLine(e.device_id, "history", f"{e.device_id} ({dev.eui64}, "
                                   f"{dev.uwb_config}): hardware delay {value} (topology) stored "
                                   f"as history, {why}: {kept} stays in force"))
    return lines
