"""Opening the database and the per-thread connections every part of the store shares."""

from __future__ import annotations

import functools
import json
import logging
import os
import sqlite3
import threading
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Iterator, TypeVar

import platformdirs

from app.errors import StoreError
from app.store import opening, schema

log = logging.getLogger(__name__)

F = TypeVar("F", bound=Callable[..., Any])

#: Environment variable that overrides the default database path (tests, scripted set-ups).
DB_ENV = "UWBC_DB"


def default_db_path() -> Path:
    """Where the user's calibration database lives unless ``--db`` says otherwise.

    ``$UWBC_DB`` if set, else ``platformdirs.user_data_path("uwbc") / "calibration.db"``.
    """
    env = os.environ.get(DB_ENV)
    if env:
        return Path(env).expanduser()
    return platformdirs.user_data_path("uwbc") / "calibration.db"


def guarded(method: F) -> F:
    """Turn SQLite errors of a store method into one-line StoreErrors."""

    @functools.wraps(method)
    def wrapper(self: "StoreBase", *args: Any, **kwargs: Any) -> Any:
        try:
            return method(self, *args, **kwargs)
        except sqlite3.Error as exc:
            raise self._store_error(exc) from None
        except UnicodeDecodeError:
            raise StoreError(f"calibration database {self.path} is damaged (bytes that are not "
                             f"text where text belongs). {opening.way_out(self.path)}") from None

    return wrapper  # type: ignore[return-value]


class StoreBase:
    """Open-or-create, checks, migrations and one SQLite connection per thread."""

    def __init__(self, path: Path | str | None = None, *, create: bool = True,
                 busy_timeout_s: float = 30.0, migrations_dir: Path | None = None,
                 full_check: bool | None = None, read_only: bool = False):
        self.path = Path(path).expanduser() if path is not None else default_db_path()
        self.busy_timeout_s = float(busy_timeout_s)
        self._migrations = schema.load_migrations(migrations_dir or schema.CALIBRATION_DB)
        self.head_version = self._migrations[-1].version
        self._local = threading.local()
        self._all: list[tuple[threading.Thread, sqlite3.Connection]] = []
        self._all_lock = threading.Lock()
        self._closed = False
        self.backup: Path | None = None  # made by this open, before migrating
        self.read_only = bool(read_only)
        self._memory: sqlite3.Connection | None = None  # read-only copy of an older schema
        if self.read_only:
            self._open_read_only(full_check)
        else:
            self._open(create, full_check)

    # -- opening ----------------------------------------------------------------------------
    def _open(self, create: bool, full_check: bool | None) -> None:
        path = self.path
        if path.is_dir():
            raise StoreError(f"calibration database {path} is a folder, not a file. Way out: "
                             f"give a file name with --db PATH.")
        existed = path.exists() and path.stat().st_size > 0
        if not path.exists():
            if not create:
                raise StoreError(f"no calibration database at {path}")
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise StoreError(f"cannot create the folder of the calibration database "
                                 f"{path}: {exc.strerror}") from None
        version = opening.check_existing(path, self.head_version, full_check) if existed else 0
        try:
            conn = self._conn()
            opening.enable_wal(conn, path)
            if version < self.head_version:
                if existed and (version > 0 or self._has_tables(conn)):
                    self.backup = schema.backup_database(conn, path, version)
                old, new = schema.apply_migrations(conn, self._migrations, path)
                if old != new:
                    log.info("calibration database %s: schema %d -> %d", path, old, new)
        except sqlite3.Error as exc:
            self.close()
            raise self._store_error(exc) from None
        except BaseException:
            self.close()
            raise

    def _open_read_only(self, full_check: bool | None) -> None:
        """Open for reading only: nothing is written in the file or beside it.

        A database of an older schema is copied into memory and migrated there, so the
        queries of the current schema work on it while the file stays as it is.
        """
        path = self.path
        if path.is_dir():
            raise StoreError(f"calibration database {path} is a folder, not a file. Way out: "
                             f"give a file name with --db PATH.")
        if not (path.exists() and path.stat().st_size > 0):
            raise StoreError(f"no calibration database at {path}")
        version = opening.check_existing(path, self.head_version, full_check)
        try:
            conn = self._conn()
            if version < self.head_version:
                memory = sqlite3.connect(":memory:", isolation_level=None, check_same_thread=False)
                conn.backup(memory)
                self._memory = memory
                schema.apply_migrations(memory, self._migrations, path)
                memory.execute("PRAGMA foreign_keys = ON")
                log.info("calibration database %s (schema %d) read through a copy migrated in "
                         "memory; the file is not changed", path, version)
        except sqlite3.Error as exc:
            self.close()
            raise self._store_error(exc) from None
        except BaseException:
            self.close()
            raise

    @staticmethod
    def _has_tables(conn: sqlite3.Connection) -> bool:
        return conn.execute("SELECT count(*) FROM sqlite_schema").fetchone()[0] > 0

    def _store_error(self, exc: sqlite3.Error) -> StoreError:
        text = str(exc)
        if "locked" in text or "busy" in text:
            return StoreError(f"calibration database {self.path} is busy: another program is "
                              f"writing to it ({text}). Way out: wait for it, or close it.")
        if isinstance(exc, sqlite3.DatabaseError) and ("malformed" in text
                                                       or "not a database" in text):
            return StoreError(f"calibration database {self.path} is damaged ({text}). "
                              f"{opening.way_out(self.path)}")
        return StoreError(f"calibration database {self.path}: {text}")

    # -- connections ------------------------------------------------------------------------
    def _conn(self) -> sqlite3.Connection:
        """This thread's connection (sqlite3 objects are never shared between threads)."""
        if self._closed:
            raise StoreError(f"calibration database {self.path} is closed")
        if self._memory is not None:
            return self._memory  # one in-memory copy; a read-only listing has one thread
        conn = getattr(self._local, "conn", None)
        if conn is None:
            if self.read_only:
                conn = opening.connect_read_only(self.path, busy_timeout_s=self.busy_timeout_s)
            else:
                conn = opening.connect(self.path, busy_timeout_s=self.busy_timeout_s)
            self._local.conn = conn
            with self._all_lock:
                # close the connections of threads that have ended (short-lived GUI workers)
                alive = [(t, c) for t, c in self._all if t.is_alive()]
                for t, c in self._all:
                    if not t.is_alive():
                        c.close()
                self._all = [*alive, (threading.current_thread(), conn)]
        return conn

    @contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
        """A write transaction on this thread's connection (BEGIN IMMEDIATE: no upgrade races)."""
        conn = self._conn()
        conn.execute("BEGIN IMMEDIATE")
        try:
            yield conn
        except BaseException:
            if conn.in_transaction:
                conn.execute("ROLLBACK")
            raise
        conn.execute("COMMIT")

    @contextmanager
    def _snapshot(self) -> Iterator[sqlite3.Connection]:
        """A read transaction: several queries see one consistent state."""
        conn = self._conn()
        if conn.in_transaction:
            yield conn
            return
        conn.execute("BEGIN")
        try:
            yield conn
        finally:
            if conn.in_transaction:
                conn.execute("COMMIT")

    def close(self) -> None:
        """Close every connection this store opened (idempotent)."""
        self._closed = True
        with self._all_lock:
            conns, self._all = self._all, []
        if self._memory is not None:
            conns.append((threading.current_thread(), self._memory))
            self._memory = None
        for _, conn in conns:
            try:
                conn.close()
            except sqlite3.Error as exc:  # pragma: no cover - closing never matters for data
                log.warning("closing %s: %s", self.path, exc)
        self._local = threading.local()

    def __enter__(self) -> "StoreBase":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- facts about the file ----------------------------------------------------------------
    @property
    @guarded
    def schema_version(self) -> int:
        """``PRAGMA user_version``."""
        return schema.user_version(self._conn())

    @property
    @guarded
    def journal_mode(self) -> str:
        """``wal`` for every store database."""
        return str(self._conn().execute("PRAGMA journal_mode").fetchone()[0]).lower()

    @guarded
    def integrity_check(self, full: bool = True) -> list[str]:
        """``["ok"]`` or the problems SQLite finds (integrity_check, or quick_check)."""
        pragma = "integrity_check" if full else "quick_check"
        return [r[0] for r in self._conn().execute(f"PRAGMA {pragma}").fetchall()]

    def _load_json(self, text: str | None, what: str) -> Any:
        if not text:
            return {}
        try:
            return json.loads(text)
        except ValueError:
            raise StoreError(f"calibration database {self.path}: {what} holds damaged JSON. "
                             f"{opening.way_out(self.path)}") from None
