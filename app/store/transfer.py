"""Export and import of device calibrations, so two installers' laptops can merge fleets.

The file is JSON (``format`` "uwbc-calibrations", ``format_version`` 1): every device with
its whole calibration history, each record with the uid it was created with and whether it
is in force. Importing adds what is new (a record already present, by uid or by content, is
not duplicated) and, where a new record in force on the other side meets a different record
in force here for the same quantity, keeps the better measurement in force: smaller
uncertainty, then newer (equal: the local one). Every such conflict is reported; the other
record stays in the history. A record already known is not contested again, so importing a
file twice changes nothing the second time.
"""

from __future__ import annotations

import json
import sqlite3
from dataclasses import asdict
from pathlib import Path
from typing import Any, Callable

from app.core.files.checks import shown
from app.core.files.ids import check_id
from app.core.files.outputs import write_text
from app.core.files.textfiles import read_json
from app.errors import InputError
from app.store.base import guarded
from app.store.calibrations import (BIAS_COLS, CLOCK_COLS, HW_COLS, MAX_A4_M, MAX_CLOCK_PPM,
                                    TOPOLOGY_METHOD, method_rank,
                                    MAX_DELAY_NS, finite)
from app.store.values import (BiasRecord, ClockOffsetRecord, Conflict, Device, HwDelayRecord,
                              ImportReport, ROLES, UwbConfig, iso_time, normalize_eui64,
                              utc_now)

FORMAT = "uwbc-calibrations"
FORMAT_VERSION = 1
_INFO = ("short_id", "role", "label", "board", "antenna", "firmware", "uwb_config")

# quantity -> (record class, table, alias, columns, list key in the file, value fields)
_KINDS: dict[str, tuple] = {
    "hw_delay": (HwDelayRecord, "hw_delays", "h", HW_COLS, "hw_delays", ("delay_ns", "std_ns")),
    "bias": (BiasRecord, "bias_records", "b", BIAS_COLS, "bias",
             ("a1", "a2", "a3", "a4", "a4_std_m", "rms_m", "n")),
    "clock": (ClockOffsetRecord, "clock_offsets", "c", CLOCK_COLS, "clock_offsets",
              ("kind", "clock_ppm", "std_ppm", "reference", "temperature_c")),
}


def _describe(quantity: str, rec: Any) -> str:
    unc = rec.uncertainty
    date = rec.measured_at[:19].replace("T", " ")
    if quantity == "hw_delay":
        value, unit = rec.delay_ns, "ns"
    elif quantity == "bias":
        value, unit = rec.a4, "m (a4)"
    else:
        value, unit = rec.clock_ppm, "ppm"
    std = "?" if unc == float("inf") else f"{unc:.4g}"
    return f"{value:.4f} +- {std} {unit} measured {date}"


def _better(local: Any, imported: Any) -> tuple[str, str]:
    """Which record stays in force, and why: a measured hardware delay over a topology
    estimate, then smaller uncertainty, then newer, else local."""
    if isinstance(local, HwDelayRecord) and method_rank(local.method) != method_rank(imported.method):
        if method_rank(imported.method) > method_rank(local.method):
            return "imported", f"measured ({imported.method}) over a {TOPOLOGY_METHOD} estimate"
        return "local", f"measured ({local.method}) over a {TOPOLOGY_METHOD} estimate"
    lu, iu = local.uncertainty, imported.uncertainty
    if iu < lu:
        return "imported", f"smaller uncertainty, {iu:.4g} < {lu:.4g}"
    if lu < iu:
        return "local", f"smaller uncertainty, {lu:.4g} < {iu:.4g}" if iu != float("inf") else \
            "the imported record has no uncertainty"
    if imported.measured_at > local.measured_at:
        return "imported", "same uncertainty, newer measurement"
    if local.measured_at > imported.measured_at:
        return "local", "same uncertainty, newer measurement"
    return "local", "same uncertainty and date"


class TransferMixin:
    """Export / import methods of :class:`app.store.CalibrationStore`."""

    @guarded
    def export_calibrations(self, path: Path | str | None = None,
                            eui64s: list[str] | None = None) -> dict[str, Any]:
        """Every device (or those listed) with its calibration history, as the export document.

        With ``path`` the document is also written there (atomically).
        """
        wanted = None if eui64s is None else {normalize_eui64(e) for e in eui64s}
        devices_out = []
        with self._snapshot() as conn:
            for dev in self.devices():
                if wanted is not None and dev.eui64 not in wanted:
                    continue
                entry: dict[str, Any] = {k: _stored_text(getattr(dev, k)) for k in
                                         ("eui64", *_INFO, "first_seen", "last_seen")}
                for quantity, (cls, table, alias, cols, key, _) in _KINDS.items():
                    rows = conn.execute(
                        f"SELECT {cols}, {alias}.is_current FROM {table} {alias} JOIN devices d ON "
                        f"d.id = {alias}.device_id WHERE d.eui64 = ? ORDER BY {alias}.measured_at, "
                        f"{alias}.id", (dev.eui64,)).fetchall()
                    recs = []
                    for row in rows:
                        d = asdict(cls(*row[:-1]))
                        d.pop("eui64")
                        d["current"] = bool(row[-1])
                        recs.append(d)
                    entry[key] = recs
                devices_out.append(entry)
        doc = {"format": FORMAT, "format_version": FORMAT_VERSION, "exported_at": utc_now(),
               "source": self.path.name, "devices": devices_out}
        if path is not None:
            write_text(path, json.dumps(doc, indent=1) + "\n", inputs=[self.path],
                       what="fleet export")
        return doc

    @guarded
    def import_calibrations(self, path: Path | str) -> ImportReport:
        """Merge an export file into this database in one transaction; see the module doc."""
        source = Path(path)
        parsed = _parse_export(source)
        origin = f"import {source.name}"
        added = known = n_records = duplicates = 0
        conflicts: list[Conflict] = []
        notes: list[str] = []
        with self._tx() as conn:
            for info, records in parsed:
                existing = self._device(conn, info.eui64)
                if existing is None:
                    added += 1
                    conn.execute(
                        "INSERT INTO devices (eui64, short_id, role, label, board, antenna, "
                        "firmware, uwb_config, first_seen, last_seen) VALUES (?,?,?,?,?,?,?,?,?,?)",
                        (info.eui64, *(getattr(info, k) for k in _INFO),
                         info.first_seen or utc_now(), info.last_seen or utc_now()))
                else:
                    known += 1
                    notes += self._merge_info(conn, existing, info)
                for quantity, recs in records.items():
                    n_new, n_dup, cands = self._add_records(conn, quantity, recs, origin, notes)
                    n_records += n_new
                    duplicates += n_dup
                    for cand in cands:
                        c = self._settle_current(conn, quantity, cand)
                        if c is not None:
                            conflicts.append(c)
        return ImportReport(source=str(source), devices_added=added, devices_known=known,
                            records_added=n_records, duplicates=duplicates,
                            conflicts=tuple(conflicts), notes=tuple(notes))

    def _merge_info(self, conn: sqlite3.Connection, local: Device, info: Device) -> list[str]:
        """Fill device fields the local entry lacks; report those that differ (local kept)."""
        notes = []
        for k in _INFO:
            mine, theirs = getattr(local, k), getattr(info, k)
            if theirs is None:
                continue
            if mine is None:
                conn.execute(f"UPDATE devices SET {k} = ? WHERE eui64 = ?", (theirs, local.eui64))
            elif mine != theirs:
                notes.append(f"device {local.eui64}: kept local {k} {mine!r} "
                             f"(imported {theirs!r})")
        return notes

    def _add_records(self, conn: sqlite3.Connection, quantity: str,
                     recs: list[tuple[Any, bool]], origin: str, notes: list[str]
                     ) -> tuple[int, int, list[Any]]:
        """Insert new records as history; returns (added, duplicates, new records in force there)."""
        cls, table, alias, cols, _, value_fields = _KINDS[quantity]
        insert: Callable = {"hw_delay": self._insert_hw, "bias": self._insert_bias,
                            "clock": self._insert_clock}[quantity]
        added = dup = 0
        candidates = []
        for rec, current in recs:
            same_uid = conn.execute(f"SELECT {cols} FROM {table} {alias} JOIN devices d ON "
                                    f"d.id = {alias}.device_id WHERE {alias}.uid = ?",
                                    (rec.uid,)).fetchone()
            local = cls(*same_uid) if same_uid else self._same_content(conn, quantity, rec)
            if local is not None:
                # Known already: whether it is in force here was decided when it first came.
                dup += 1
                if same_uid and _values(local, value_fields) != _values(rec, value_fields):
                    notes.append(f"device {rec.eui64}: {quantity} record {rec.uid} differs from "
                                 f"the local copy with the same id; kept the local one")
                continue
            insert(conn, rec, origin=rec.origin or origin, make_current="never")
            added += 1
            if current:
                candidates.append(rec)
        return added, dup, candidates

    def _same_content(self, conn: sqlite3.Connection, quantity: str, rec: Any) -> Any:
        cls, table, alias, cols, _, value_fields = _KINDS[quantity]
        scope = "" if quantity == "clock" else f" AND {alias}.uwb_config = ?"
        params = (rec.eui64, rec.measured_at) + (() if quantity == "clock" else (rec.uwb_config,))
        for row in conn.execute(f"SELECT {cols} FROM {table} {alias} JOIN devices d ON d.id = "
                                f"{alias}.device_id WHERE d.eui64 = ? AND {alias}.measured_at = ?"
                                f"{scope}", params):
            local = cls(*row)
            if _values(local, value_fields) == _values(rec, value_fields):
                return local
        return None

    def _settle_current(self, conn: sqlite3.Connection, quantity: str, cand: Any
                        ) -> Conflict | None:
        """Make the better of the local record in force and ``cand`` the one in force."""
        cls, table, alias, cols, _, _ = _KINDS[quantity]
        if quantity == "clock" and cand.kind != "absolute":
            return None
        scope = "" if quantity == "clock" else f" AND {alias}.uwb_config = ?"
        params = (cand.eui64,) + (() if quantity == "clock" else (cand.uwb_config,))
        row = conn.execute(f"SELECT {cols}, {alias}.id FROM {table} {alias} JOIN devices d ON "
                           f"d.id = {alias}.device_id WHERE d.eui64 = ? AND {alias}.is_current"
                           f"{scope}", params).fetchone()
        cand_id = conn.execute(f"SELECT id FROM {table} WHERE uid = ?", (cand.uid,)).fetchone()[0]
        if row is not None and row[-1] == cand_id:
            return None
        conflict = None
        if row is not None:
            local = cls(*row[:-1])
            kept, reason = _better(local, cand)
            conflict = Conflict(eui64=cand.eui64, quantity=quantity,
                                uwb_config=None if quantity == "clock" else cand.uwb_config,
                                local=_describe(quantity, local),
                                imported=_describe(quantity, cand), kept=kept, reason=reason)
            if kept == "local":
                return conflict
            conn.execute(f"UPDATE {table} SET is_current = 0 WHERE id = ?", (row[-1],))
        conn.execute(f"UPDATE {table} SET is_current = 1 WHERE id = ?", (cand_id,))
        return conflict


def _values(rec: Any, names: tuple[str, ...]) -> tuple:
    return tuple(getattr(rec, n) for n in names)


def _parse_export(path: Path) -> list[tuple[Device, dict[str, list[tuple[Any, bool]]]]]:
    """Read and check a whole export file before anything is written."""
    doc = read_json(path, "calibration export")
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise InputError(f"{path}: not a calibration export (no \"format\": \"{FORMAT}\")")
    version = doc.get("format_version")
    if not isinstance(version, int) or version < 1:
        raise InputError(f"{path}: format_version {version!r} is not a version number")
    if version > FORMAT_VERSION:
        raise InputError(f"{path}: written in export format {version}, this uwbc reads up to "
                         f"{FORMAT_VERSION}; export again with this version or update uwbc")
    if not isinstance(doc.get("devices"), list):
        raise InputError(f"{path}: \"devices\" is not a list")
    out = []
    for i, entry in enumerate(doc["devices"]):
        where = f"{path}: device {i + 1}"
        if not isinstance(entry, dict):
            raise InputError(f"{where}: not an object")
        try:
            eui = normalize_eui64(entry.get("eui64"))
            where = f"{path}: device {eui}"
            cfg = entry.get("uwb_config")
            _check_info(entry)
            info = Device(eui64=eui, **{k: _opt_text(entry.get(k)) for k in _INFO[:-1]},
                          uwb_config=None if cfg is None else UwbConfig.coerce(cfg).key,
                          first_seen=None if entry.get("first_seen") is None
                          else iso_time(entry["first_seen"]),
                          last_seen=None if entry.get("last_seen") is None
                          else iso_time(entry["last_seen"]))
            records = {}
            for quantity, (_, _, _, _, key, _) in _KINDS.items():
                items = entry.get(key, [])
                if not isinstance(items, list):
                    raise InputError(f"\"{key}\" is not a list")
                records[quantity] = [_parse_record(quantity, eui, item, j, key)
                                     for j, item in enumerate(items)]
        except InputError as exc:
            raise InputError(f"{where}: {exc}") from None
        out.append((info, records))
    return out


#: Longest free text of a device (board, antenna, firmware) in an import.
MAX_INFO_CHARS = 64


def _check_info(entry: dict) -> None:
    """The device fields of an import entry: ids in the id charset, a known role, short text."""
    for key in ("short_id", "label"):
        if entry.get(key) not in (None, ""):
            check_id(entry[key], key)
    role = entry.get("role")
    if role is not None and role not in ROLES:
        raise InputError(f"role {shown(role)} is not one of {', '.join(ROLES)}")
    for key in ("board", "antenna", "firmware"):
        v = entry.get(key)
        if v is not None and (not isinstance(v, str) or len(v) > MAX_INFO_CHARS
                              or any(ord(c) < 0x20 or ord(c) == 0x7F for c in v)):
            raise InputError(f"{key} {shown(v)} is not one line of at most {MAX_INFO_CHARS} "
                             "characters")


def _std(value: float | None) -> float | None:
    """An imported standard deviation; exactly 0 is no measured uncertainty (unknown).

    Taken as given, a 0 would win every conflict (smaller uncertainty) however the value was
    obtained; as unknown it wins none against a measured one.
    """
    return None if value == 0 else value


def _stored_text(value: Any) -> Any:
    """A device field as read from the database, as JSON text (a stray BLOB becomes hex)."""
    if isinstance(value, (bytes, bytearray, memoryview)):
        return bytes(value).hex()
    return value


def _opt_text(value: Any) -> str | None:
    return None if value is None or str(value) == "" else str(value)


def _parse_record(quantity: str, eui: str, item: Any, j: int, key: str) -> tuple[Any, bool]:
    if not isinstance(item, dict):
        raise InputError(f"{key}[{j}] is not an object")
    try:
        uid = item.get("uid")
        if not isinstance(uid, str) or not uid.strip():
            raise InputError("has no uid")
        if item.get("measured_at") is None:
            raise InputError("has no measured_at")
        common = dict(uid=uid, eui64=eui, measured_at=iso_time(item["measured_at"]),
                      site=_opt_text(item.get("site")), session_uid=_opt_text(item.get("session_uid")),
                      origin=_opt_text(item.get("origin")), method=_opt_text(item.get("method")))
        if quantity == "hw_delay":
            rec: Any = HwDelayRecord(
                uwb_config=UwbConfig.coerce(item.get("uwb_config")).key,
                delay_ns=finite(item.get("delay_ns"), "delay_ns", low=-MAX_DELAY_NS, high=MAX_DELAY_NS),
                std_ns=_std(finite(item.get("std_ns"), "std_ns", low=0, high=MAX_DELAY_NS, optional=True)),
                **common)
        elif quantity == "bias":
            shape = [finite(item.get(k), k, optional=True) for k in ("a1", "a2", "a3")]
            if any(v is None for v in shape) and any(v is not None for v in shape):
                raise InputError("has only some of a1, a2, a3")
            n = item.get("n")
            if n is not None and (not isinstance(n, int) or isinstance(n, bool) or n < 0):
                raise InputError(f"n {n!r} is not a count")
            rec = BiasRecord(
                uwb_config=UwbConfig.coerce(item.get("uwb_config")).key, a1=shape[0], a2=shape[1],
                a3=shape[2], a4=finite(item.get("a4"), "a4", low=-MAX_A4_M, high=MAX_A4_M),
                a4_std_m=_std(finite(item.get("a4_std_m"), "a4_std_m", low=0, high=MAX_A4_M, optional=True)),
                rms_m=finite(item.get("rms_m"), "rms_m", low=0, high=MAX_A4_M, optional=True),
                n=n, **common)
        else:
            kind = item.get("kind")
            if kind not in ("absolute", "relative"):
                raise InputError(f"kind {kind!r} is not absolute or relative")
            rec = ClockOffsetRecord(
                kind=kind, clock_ppm=finite(item.get("clock_ppm"), "clock_ppm", low=-MAX_CLOCK_PPM,
                                            high=MAX_CLOCK_PPM),
                std_ppm=_std(finite(item.get("std_ppm"), "std_ppm", low=0, high=MAX_CLOCK_PPM,
                                    optional=True)),
                reference=_opt_text(item.get("reference")),
                temperature_c=finite(item.get("temperature_c"), "temperature_c", low=-60, high=150,
                                     optional=True), **common)
    except InputError as exc:
        raise InputError(f"{key}[{j}]: {exc}") from None
    return rec, bool(item.get("current", False))

