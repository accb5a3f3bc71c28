"""CalibrationStore: the one class through which everything reads and writes the database."""

from __future__ import annotations

import logging
import sqlite3
import uuid
from pathlib import Path
from typing import Any, Iterator, Mapping

from app.errors import InputError
from app.store.base import StoreBase, guarded
from app.store.calibrations import CalibrationsMixin
from app.store.journal import (SELECT_EXCHANGE_ID, JournalWriter, event_dict, exchange_dict,
                               iter_exchanges, to_json)
from app.store.progress import ProgressMixin
from app.store.sites import SitesMixin
from app.store.transfer import TransferMixin
from app.store.values import ROLES, Device, SessionRecord, UwbConfig, iso_time, normalize_eui64, utc_now

log = logging.getLogger(__name__)

_DEVICE_COLS = ("eui64, short_id, role, label, board, antenna, firmware, uwb_config, "
                "first_seen, last_seen")



def _device_row(row) -> Device:
    """A Device from a database row; a stray BLOB in a text column becomes its hex text."""
    return Device(*(bytes(v).hex() if isinstance(v, (bytes, memoryview)) else v for v in row))


class CalibrationStore(CalibrationsMixin, SitesMixin, TransferMixin, ProgressMixin, StoreBase):
    """The local calibration database: devices, calibrations, sites, sessions and journals.

    Parameters
    ----------
    path : database file; None for :func:`default_db_path`
    create : create the file if it does not exist (otherwise StoreError)
    busy_timeout_s : how long a writer waits for another one before giving up
    read_only : open for reading only (``mode=ro``, ``immutable`` when nobody can be writing):
        no ``-wal`` / ``-shm`` beside the file, no backup, no migration of the file (an older
        schema is migrated in a copy in memory); for listing a database the user may not write

    Opening checks the file (refusing a damaged, foreign or newer one untouched), switches it
    to WAL, backs it up and migrates it to the current schema. Every thread that calls a
    method gets its own SQLite connection; :meth:`journal` gives a writer with its own one.

    Raises
    ------
    app.errors.StoreError : one line naming the file, the problem and the way out.
    """

    # -- sessions ---------------------------------------------------------------------------
    @guarded
    def begin_session(self, kind: str = "record", site: str | None = None,
                      meta: Mapping[str, Any] | None = None) -> int:
        """Start a session (a recording, a calibration, a commissioning run); returns its id."""
        if not str(kind).strip():
            raise InputError("a session needs a kind (e.g. record)")
        now = utc_now()
        with self._tx() as conn:
            site_id = self._site_id(conn, site, create=True) if site else None
            cur = conn.execute(
                "INSERT INTO sessions (uid, kind, site_id, started_at, meta) VALUES (?, ?, ?, ?, ?)",
                (uuid.uuid4().hex, str(kind), site_id, now, to_json(dict(meta or {}))))
            return int(cur.lastrowid)

    @guarded
    def end_session(self, session_id: int, received: int | None = None, lost: int | None = None,
                    meta: Mapping[str, Any] | None = None) -> None:
        """Close a session with its counts; ``meta`` is merged into the session's meta."""
        with self._tx() as conn:
            row = conn.execute("SELECT meta FROM sessions WHERE id = ?", (session_id,)).fetchone()
            if row is None:
                raise InputError(f"session {session_id} does not exist in {self.path}")
            merged = {**self._load_json(row[0], f"session {session_id}"), **dict(meta or {})}
            conn.execute("UPDATE sessions SET ended_at = ?, received = ?, lost = ?, meta = ? "
                         "WHERE id = ?", (utc_now(), received, lost, to_json(merged), session_id))

    @guarded
    def session(self, session_id: int) -> SessionRecord:
        """One session; InputError if there is none with that id."""
        rows = self._sessions("WHERE s.id = ?", (session_id,))
        if not rows:
            raise InputError(f"session {session_id} does not exist in {self.path}")
        return rows[0]

    @guarded
    def sessions(self, kind: str | None = None) -> list[SessionRecord]:
        """All sessions (optionally of one kind), oldest first."""
        if kind is None:
            return self._sessions("", ())
        return self._sessions("WHERE s.kind = ?", (kind,))

    def _sessions(self, where: str, params: tuple) -> list[SessionRecord]:
        rows = self._conn().execute(
            "SELECT s.id, s.uid, s.kind, st.name, s.started_at, s.ended_at, s.received, s.lost, "
            f"s.meta FROM sessions s LEFT JOIN sites st ON st.id = s.site_id {where} ORDER BY s.id",
            params).fetchall()
        return [SessionRecord(*r[:8], meta=self._load_json(r[8], f"session {r[0]}")) for r in rows]

    def _session_id_of_uid(self, conn, uid: str | None) -> int | None:
        if uid is None:
            return None
        row = conn.execute("SELECT id FROM sessions WHERE uid = ?", (uid,)).fetchone()
        return None if row is None else int(row[0])

    # -- the journal ------------------------------------------------------------------------
    def journal(self, session_id: int, *, synchronous: str = "FULL") -> JournalWriter:
        """A writer for the session's journal, with its own connection (for the recorder thread)."""
        return JournalWriter(self.path, session_id, busy_timeout_s=self.busy_timeout_s,
                             synchronous=synchronous)

    @guarded
    def session_exchanges(self, session_id: int) -> list[dict[str, Any]]:
        """Every exchange of a session in journal order (all fields; None where missing)."""
        return list(iter_exchanges(self._conn(), int(session_id)))

    def iter_session_exchanges(self, session_id: int, batch: int = 10_000
                               ) -> Iterator[dict[str, Any]]:
        """The exchanges of a session one by one, without loading a long recording at once."""
        try:
            yield from iter_exchanges(self._conn(), int(session_id), batch=batch)
        except sqlite3.Error as exc:
            raise self._store_error(exc) from None

    @guarded
    def exchanges_between(self, session_id: int, a: str, b: str) -> list[dict[str, Any]]:
        """Exchanges of one pair of devices, either one initiating, in journal order."""
        # One indexed search per direction (exchanges_by_pair), merged by journal order: with
        # an OR the planner may walk the whole session instead.
        sid = int(session_id)
        one = f"{SELECT_EXCHANGE_ID} WHERE session_id = ? AND initiator = ? AND responder = ?"
        rows = self._conn().execute(f"{one} UNION ALL {one} ORDER BY 1",
                                    (sid, a, b, sid, b, a) if a != b else (sid, a, b, -1, a, b))
        return [exchange_dict(r[1:]) for r in rows]

    @guarded
    def exchanges_in_window(self, session_id: int, t0_s: float, t1_s: float
                            ) -> list[dict[str, Any]]:
        """Exchanges with t0_s <= time_s < t1_s (index exchanges_by_time)."""
        return list(iter_exchanges(self._conn(), int(session_id), " AND time_s >= ? AND time_s < ?",
                                   (float(t0_s), float(t1_s))))

    @guarded
    def exchange_counts(self, session_id: int) -> dict[str, int]:
        """Number of exchanges each device initiated in a session."""
        rows = self._conn().execute(
            "SELECT initiator, count(*) FROM exchanges WHERE session_id = ? GROUP BY initiator",
            (int(session_id),)).fetchall()
        return {r[0]: int(r[1]) for r in rows}

    @guarded
    def session_events(self, session_id: int) -> list[dict[str, Any]]:
        """Device events of a session in the order they were written."""
        rows = self._conn().execute(
            "SELECT kind, reporter, seq, time_s, payload FROM events WHERE session_id = ? "
            "ORDER BY id", (int(session_id),)).fetchall()
        return [event_dict(r) for r in rows]

    # -- devices ----------------------------------------------------------------------------
    @guarded
    def upsert_device(self, eui64: str, short_id: str | None = None, role: str | None = None,
                      board: str | None = None, antenna: str | None = None,
                      firmware: str | None = None, label: str | None = None,
                      uwb_config: UwbConfig | Mapping[str, Any] | str | None = None,
                      seen_at: Any = None) -> Device:
        """Add a device or update what is given (None keeps the stored value); returns it."""
        eui = normalize_eui64(eui64)
        if role is not None and role not in ROLES:
            raise InputError(f"device {eui}: role {role!r} is not one of {', '.join(ROLES)}")
        cfg = None if uwb_config is None else UwbConfig.coerce(uwb_config).key
        when = iso_time(seen_at)
        fields = {"short_id": short_id, "role": role, "board": board, "antenna": antenna,
                  "firmware": firmware, "label": label, "uwb_config": cfg}
        fields = {k: (None if v is None else str(v)) for k, v in fields.items()}
        with self._tx() as conn:
            conn.execute(
                "INSERT INTO devices (eui64, short_id, role, label, board, antenna, firmware, "
                "uwb_config, first_seen, last_seen) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?) "
                "ON CONFLICT (eui64) DO UPDATE SET "
                + ", ".join(f"{k} = coalesce(excluded.{k}, {k})" for k in fields)
                + ", last_seen = max(last_seen, excluded.last_seen), "
                "first_seen = min(first_seen, excluded.first_seen)",
                (eui, fields["short_id"], fields["role"], fields["label"], fields["board"],
                 fields["antenna"], fields["firmware"], fields["uwb_config"], when, when))
            return self._device(conn, eui)

    @guarded
    def device(self, eui64: str) -> Device | None:
        """The device with that EUI-64, or None."""
        return self._device(self._conn(), normalize_eui64(eui64))

    @guarded
    def devices(self) -> list[Device]:
        """Every known device, by short id then EUI-64."""
        rows = self._conn().execute(
            f"SELECT {_DEVICE_COLS} FROM devices ORDER BY coalesce(short_id, label, eui64), eui64"
        ).fetchall()
        return [_device_row(r) for r in rows]

    @guarded
    def find_devices(self, short_id: str) -> list[Device]:
        """Devices that go by a short id (or label), newest seen first."""
        rows = self._conn().execute(
            f"SELECT {_DEVICE_COLS} FROM devices WHERE short_id = ? OR label = ? "
            "ORDER BY last_seen DESC", (short_id, short_id)).fetchall()
        return [_device_row(r) for r in rows]

    @staticmethod
    def _device(conn, eui: str) -> Device | None:
        row = conn.execute(f"SELECT {_DEVICE_COLS} FROM devices WHERE eui64 = ?", (eui,)).fetchone()
        return None if row is None else _device_row(row)

    def _device_id(self, conn, eui64: str, create: bool = True) -> int:
        """Row id of a device, adding a bare entry for an unknown EUI-64 when ``create``."""
        eui = normalize_eui64(eui64)
        row = conn.execute("SELECT id FROM devices WHERE eui64 = ?", (eui,)).fetchone()
        if row is not None:
            return int(row[0])
        if not create:
            raise InputError(f"device {eui} is not in the calibration database {self.path}")
        now = utc_now()
        cur = conn.execute("INSERT INTO devices (eui64, first_seen, last_seen) VALUES (?, ?, ?)",
                           (eui, now, now))
        return int(cur.lastrowid)


def open_store(path: Path | str | None = None, **kwargs: Any) -> CalibrationStore:
    """Open (or create) the calibration database at ``path`` (default: the user's)."""
    return CalibrationStore(path, **kwargs)
