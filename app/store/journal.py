"""The session journal: raw exchanges and device events written as they arrive.

A :class:`JournalWriter` has its own SQLite connection and writes one transaction per
``append`` call; when the call returns the rows are committed (WAL, ``synchronous=FULL``), so
a crash or ``kill -9`` afterwards cannot lose them. Readers on other connections see whole
batches or nothing and are never blocked by the writer (WAL).
"""

from __future__ import annotations

import json
import logging
import math
import operator
import sqlite3
import threading
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping, Sequence

from app.core.ranging.exchange import EXCHANGE_FIELDS, EXCHANGE_FIELD_NAMES
from app.errors import InputError, StoreError
from app.store.opening import connect

log = logging.getLogger(__name__)

EVENT_FIELD_NAMES = ("kind", "reporter", "seq", "time_s", "payload")
_INT64 = (-(1 << 63), 1 << 63)


def _to_int(v: Any) -> int | None:
    if type(v) is int:
        if not _INT64[0] <= v < _INT64[1]:
            raise OverflowError(v)
        return v
    if isinstance(v, bool):
        raise TypeError("a bool is not a tick count")
    if isinstance(v, float):
        if math.isnan(v):
            return None
        if not v.is_integer():
            raise ValueError(v)
        return _to_int(int(v))
    if isinstance(v, str):
        text = v.strip()
        return _to_int(int(text)) if text else None
    try:
        return _to_int(operator.index(v))  # numpy integers
    except TypeError:
        return _to_int(float(v))           # numpy floats and the like


def _to_float(v: Any) -> float | None:
    if type(v) is float:
        return v
    if isinstance(v, bool):
        raise TypeError("a bool is not a measurement")
    if isinstance(v, str):
        text = v.strip()
        return float(text) if text else None
    return float(v)


def _to_str(v: Any) -> str:
    return v if type(v) is str else str(v)


_CONVERT = {int: _to_int, float: _to_float, str: _to_str}
_CONVERTERS = tuple((name, _CONVERT[kind]) for name, kind, _ in EXCHANGE_FIELDS)
_FIELD_SET = frozenset(EXCHANGE_FIELD_NAMES)
_COLUMNS = ", ".join(("session_id", *EXCHANGE_FIELD_NAMES, "extra"))
INSERT_EXCHANGE = (f"INSERT INTO exchanges ({_COLUMNS}) "
                   f"VALUES ({', '.join('?' * (len(EXCHANGE_FIELD_NAMES) + 2))})")
SELECT_EXCHANGE = f"SELECT {', '.join(EXCHANGE_FIELD_NAMES)}, extra FROM exchanges"
SELECT_EXCHANGE_ID = f"SELECT id, {', '.join(EXCHANGE_FIELD_NAMES)}, extra FROM exchanges"
INSERT_EVENT = ("INSERT INTO events (session_id, kind, reporter, seq, time_s, payload) "
                "VALUES (?, ?, ?, ?, ?, ?)")


def json_default(obj: Any) -> Any:
    """JSON for numpy scalars and arrays and other odd values (never fails)."""
    if hasattr(obj, "tolist"):
        return obj.tolist()
    if hasattr(obj, "item"):
        return obj.item()
    if isinstance(obj, (set, frozenset, tuple)):
        return list(obj)
    if isinstance(obj, bytes):
        return obj.hex()
    return str(obj)


def to_json(value: Any) -> str:
    """Compact JSON text of a value."""
    return json.dumps(value, default=json_default, separators=(",", ":"))


def exchange_values(session_id: int, row: Mapping[str, Any]) -> tuple:
    """The insert parameters of one exchange row.

    A value that does not fit its column's type (e.g. text where ticks belong) is kept
    unchanged in ``extra`` and the column stays NULL, so the journal never drops what it got.
    """
    values: list[Any] = [session_id]
    extra: dict[str, Any] | None = None
    get = row.get
    for name, conv in _CONVERTERS:
        v = get(name)
        if v is not None:
            try:
                v = conv(v)
            except (TypeError, ValueError, OverflowError):
                if extra is None:
                    extra = {}
                extra[name] = v
                v = None
        values.append(v)
    if not row.keys() <= _FIELD_SET:
        if extra is None:
            extra = {}
        for k, v in row.items():
            if k not in _FIELD_SET:
                extra[str(k)] = v
    values.append(None if extra is None else to_json(extra))
    return tuple(values)


def exchange_dict(record: Sequence[Any]) -> dict[str, Any]:
    """A journal row as the dict that was appended (every field; extra keys merged back)."""
    d = dict(zip(EXCHANGE_FIELD_NAMES, record))
    extra = record[-1]
    if extra:
        d.update(json.loads(extra))
    return d


def event_values(session_id: int, row: Mapping[str, Any], index: int) -> tuple:
    """Insert parameters of one event; keys beyond the event fields go into its payload."""
    if not isinstance(row, Mapping):
        raise InputError(f"event {index}: expected a dict, got {type(row).__name__}")
    kind = row.get("kind")
    if kind is None or str(kind).strip() == "":
        raise InputError(f"event {index}: has no kind")
    payload = row.get("payload")
    payload = dict(payload) if isinstance(payload, Mapping) else (
        {} if payload is None else {"value": payload})
    for k, v in row.items():
        if k not in EVENT_FIELD_NAMES:
            payload[str(k)] = v
    seq, time_s = row.get("seq"), row.get("time_s")
    try:
        seq = _to_int(seq) if seq is not None else None
    except (TypeError, ValueError, OverflowError):
        payload["seq"], seq = seq, None
    try:
        time_s = _to_float(time_s) if time_s is not None else None
    except (TypeError, ValueError):
        payload["time_s"], time_s = time_s, None
    reporter = row.get("reporter")
    return (session_id, str(kind), None if reporter is None else str(reporter), seq, time_s,
            to_json(payload))


def event_dict(record: Sequence[Any]) -> dict[str, Any]:
    """An event row as a dict with kind, reporter, seq, time_s and payload (dict)."""
    kind, reporter, seq, time_s, payload = record
    return {"kind": kind, "reporter": reporter, "seq": seq, "time_s": time_s,
            "payload": json.loads(payload) if payload else {}}


class JournalWriter:
    """Appends exchanges and events of one session over its own connection.

    Meant for one thread (the recorder's); a lock makes accidental sharing safe. Use it as a
    context manager or call :meth:`close`.
    """

    def __init__(self, path: Path, session_id: int, *, busy_timeout_s: float = 30.0,
                 synchronous: str = "FULL"):
        self.path = Path(path)
        self.session_id = int(session_id)
        self._lock = threading.Lock()
        try:
            self._conn: sqlite3.Connection | None = connect(
                self.path, busy_timeout_s=busy_timeout_s, synchronous=synchronous)
            found = self._conn.execute("SELECT ended_at FROM sessions WHERE id = ?",
                                       (self.session_id,)).fetchone()
        except sqlite3.Error as exc:
            raise StoreError(f"calibration database {self.path}: cannot open the journal "
                             f"({exc})") from None
        if found is None:
            self._conn.close()
            raise InputError(f"session {self.session_id} does not exist in {self.path}")
        self.appended = 0

    def append(self, rows: Iterable[Mapping[str, Any]]) -> int:
        """Write exchanges in one transaction; committed when this returns.

        Parameters
        ----------
        rows : dicts keyed by ``app.core.ranging.exchange.EXCHANGE_FIELD_NAMES``; missing keys are
            NULL, other keys are kept in the ``extra`` JSON column.

        Returns
        -------
        int : the number of rows written.
        """
        params = []
        for i, row in enumerate(rows):
            if not isinstance(row, Mapping):
                raise InputError(f"journal row {i}: expected a dict, got {type(row).__name__}")
            params.append(exchange_values(self.session_id, row))
        n = self._write(INSERT_EXCHANGE, params)
        self.appended += n
        return n

    def append_events(self, rows: Iterable[Mapping[str, Any]]) -> int:
        """Write device events (kind, reporter, seq, time_s, payload) in one transaction."""
        params = [event_values(self.session_id, row, i) for i, row in enumerate(rows)]
        return self._write(INSERT_EVENT, params)

    def _write(self, sql: str, params: list[tuple]) -> int:
        if not params:
            return 0
        with self._lock:
            conn = self._conn
            if conn is None:
                raise StoreError(f"the journal of session {self.session_id} is closed")
            try:
                conn.execute("BEGIN IMMEDIATE")
                try:
                    conn.executemany(sql, params)
                    conn.execute("COMMIT")
                except BaseException:
                    if conn.in_transaction:
                        conn.execute("ROLLBACK")
                    raise
            except sqlite3.Error as exc:
                raise StoreError(f"calibration database {self.path}: journal write failed "
                                 f"({exc})") from None
        return len(params)

    def close(self) -> None:
        """Close the connection (idempotent)."""
        with self._lock:
            if self._conn is not None:
                self._conn.close()
                self._conn = None

    def __enter__(self) -> "JournalWriter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def iter_exchanges(conn: sqlite3.Connection, session_id: int, where: str = "",
                   params: tuple = (), batch: int = 10_000) -> Iterator[dict[str, Any]]:
    """Exchanges of a session in journal order, optionally filtered (``where`` is SQL)."""
    sql = f"{SELECT_EXCHANGE} WHERE session_id = ?{where} ORDER BY id"
    cur = conn.execute(sql, (session_id, *params))
    while True:
        chunk = cur.fetchmany(batch)
        if not chunk:
            return
        for rec in chunk:
            yield exchange_dict(rec)
