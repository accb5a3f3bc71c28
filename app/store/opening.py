"""Checks before a calibration database is opened for writing, and connection set-up.

A file that is not SQLite, is damaged, belongs to another program or has a newer schema is
refused with one line that says what is wrong and the way out, and is left exactly as it was:
the checks read the header with plain file I/O and open SQLite read-only and ``immutable``
(no lock, no ``-wal`` / ``-shm`` files created) unless the file already has a ``-wal``.
"""

from __future__ import annotations

import logging
import os
import sqlite3
import struct
from dataclasses import dataclass
from pathlib import Path

from app.errors import StoreError
from app.store.schema import APPLICATION_ID, backups_of

log = logging.getLogger(__name__)

SQLITE_MAGIC = b"SQLite format 3\x00"

#: How an existing file is checked on open, by size. Up to 32 MB (about 200,000 exchanges):
#: ``PRAGMA integrity_check``. Up to 512 MB: ``quick_check``, about five times faster, which
#: reads every page and b-tree but does not compare indexes with their tables. Larger (months
#: of recordings): ``quick_check`` of every table but the journal (``exchanges``, ``events``),
#: whose pages SQLite checks as they are read; the file size is checked against the header.
FULL_CHECK_LIMIT_BYTES = 32 * 1024 * 1024
QUICK_CHECK_LIMIT_BYTES = 512 * 1024 * 1024
JOURNAL_TABLES = ("exchanges", "events")


@dataclass(frozen=True)
class Header:
    """The fields of the 100-byte SQLite header that decide whether to open a file."""

    page_size: int
    wal: bool            # file format version bytes say WAL
    page_count: int | None  # size in pages, when the header's value is valid
    user_version: int    # schema version (offset 60)
    application_id: int  # offset 68


def read_header(path: Path) -> Header | None:
    """The SQLite header of ``path``; None for an empty file.

    Raises
    ------
    StoreError
        If the file does not start like an SQLite database.
    """
    try:
        with open(path, "rb") as f:
            head = f.read(100)
    except OSError as exc:
        raise StoreError(f"calibration database {path} cannot be read ({exc.strerror}). Way "
                         f"out: fix its permissions, or start a new database with --db NEWPATH."
                         ) from None
    if not head:
        return None
    if len(head) < 100 or head[:16] != SQLITE_MAGIC:
        what = "too short to be" if head[:16] == SQLITE_MAGIC else "not"
        raise StoreError(f"calibration database {path} is {what} an SQLite database file (no "
                         f"SQLite header); it was left untouched. {way_out(path)}")
    page_size = struct.unpack(">H", head[16:18])[0]
    change_counter, pages, valid_for = (struct.unpack(">I", head[o:o + 4])[0] for o in (24, 28, 92))
    return Header(page_size=65536 if page_size == 1 else page_size, wal=head[18] == 2,
                  page_count=pages if pages and valid_for == change_counter else None,
                  user_version=struct.unpack(">I", head[60:64])[0],
                  application_id=struct.unpack(">I", head[68:72])[0])


def way_out(path: Path) -> str:
    """The sentence telling the technician how to go on with a refused database."""
    backups = backups_of(path)
    if backups:
        return (f"Way out: restore the newest backup {backups[0]} (copy it to {path}), or start "
                f"a new database with --db NEWPATH.")
    return f"Way out: start a new database with --db NEWPATH (or move {path.name} away)."


def newer_version_message(path: Path, version: int, head: int) -> str:
    """Refusal of a database written by a newer uwbc."""
    return (f"calibration database {path} has schema version {version}, but this uwbc supports "
            f"up to version {head}; it was left untouched. Way out: open it with a newer uwbc, "
            f"or start a new database with --db NEWPATH.")


def _readonly_uri(path: Path) -> str:
    uri = path.resolve().as_uri() + "?mode=ro"
    # Without a -wal file nobody is writing in WAL mode: read the main file as immutable, which
    # creates no -shm / -wal files beside it. With one, read it properly (it holds commits).
    if not wal_file(path).exists():
        uri += "&immutable=1"
    return uri


def wal_file(path: Path) -> Path:
    return path.with_name(path.name + "-wal")


def check_existing(path: Path, head: int, full_check: bool | None = None) -> int:
    """Verify an existing, non-empty database without changing a byte of it.

    Parameters
    ----------
    path : the database file
    head : newest schema version the code supports
    full_check : integrity_check (True) or quick_check (False) of everything; None chooses
        by file size (see FULL_CHECK_LIMIT_BYTES)

    Returns
    -------
    int : its schema version (``PRAGMA user_version``)

    Raises
    ------
    StoreError : not SQLite, damaged, another program's, or newer than ``head``.
    """
    header = read_header(path)
    if header is None:
        return 0
    if header.user_version > head:
        raise StoreError(newer_version_message(path, header.user_version, head))
    size = path.stat().st_size
    if header.page_count and not wal_file(path).exists() \
            and size < header.page_count * header.page_size:
        raise StoreError(f"calibration database {path} is damaged (the file is shorter than its "
                         f"header says: truncated); it was left untouched. {way_out(path)}")
    if full_check is None:
        mode = ("full" if size <= FULL_CHECK_LIMIT_BYTES else
                "quick" if size <= QUICK_CHECK_LIMIT_BYTES else "core")
    else:
        mode = "full" if full_check else "quick"
    try:
        conn = sqlite3.connect(_readonly_uri(path), uri=True, isolation_level=None)
    except sqlite3.Error as exc:
        raise StoreError(f"calibration database {path} cannot be opened ({exc}); it was left "
                         f"untouched. {way_out(path)}") from None
    # a damaged file can make the check's own messages invalid UTF-8
    conn.text_factory = lambda b: b.decode("utf-8", "replace")
    version = app_id = n_objects = 0
    try:
        try:
            problems = _check(conn, mode)
            version = int(conn.execute("PRAGMA user_version").fetchone()[0])
            app_id = int(conn.execute("PRAGMA application_id").fetchone()[0])
            n_objects = int(conn.execute("SELECT count(*) FROM sqlite_schema").fetchone()[0])
        except sqlite3.DatabaseError as exc:
            problems = [str(exc)]
        except UnicodeDecodeError:  # SQLite's own error text quoted damaged bytes
            problems = ["unreadable bytes where text belongs"]
    finally:
        conn.close()
    if problems != ["ok"]:
        lines = [ln.strip() for p in problems for ln in p.splitlines()]
        detail = "; ".join([ln for ln in lines if ln and not ln.startswith("***")][:2])
        raise StoreError(f"calibration database {path} is damaged (integrity check: {detail}); "
                         f"it was left untouched. {way_out(path)}")
    if version > head:
        raise StoreError(newer_version_message(path, version, head))
    if app_id != APPLICATION_ID and (app_id != 0 or n_objects > 0):
        raise StoreError(f"{path} is an SQLite database of another program, not a uwbc "
                         f"calibration database (application id {app_id:#x}); it was left "
                         f"untouched. Way out: give the calibration database with --db PATH, "
                         f"or a new file name to start one.")
    return version


def _check(conn: sqlite3.Connection, mode: str) -> list[str]:
    """``["ok"]`` or the first problems found (see FULL_CHECK_LIMIT_BYTES for the modes)."""
    if mode != "core":
        pragma = "integrity_check(5)" if mode == "full" else "quick_check(5)"
        return [r[0] for r in conn.execute(f"PRAGMA {pragma}").fetchall()]
    names = [r[0] for r in conn.execute("SELECT name FROM sqlite_schema WHERE type = 'table'")]
    for name in names:
        if name in JOURNAL_TABLES:
            continue
        quoted = name.replace('"', '""')
        problems = [r[0] for r in conn.execute(f'PRAGMA quick_check("{quoted}")').fetchall()]
        if problems != ["ok"]:
            return problems
    return ["ok"]


def connect(path: Path, *, busy_timeout_s: float, synchronous: str = "FULL") -> sqlite3.Connection:
    """A read-write connection in autocommit mode with the store's settings.

    Foreign keys on; ``busy_timeout`` so that writers queue instead of failing; the
    ``synchronous`` level (FULL: a commit survives a power cut, not only a killed process).
    The connection is created usable from any thread, but each is used by one thread only.
    """
    if synchronous not in ("OFF", "NORMAL", "FULL", "EXTRA"):
        raise ValueError(f"synchronous {synchronous!r}")
    conn = sqlite3.connect(str(path), timeout=busy_timeout_s, isolation_level=None,
                           check_same_thread=False)
    try:
        conn.execute("PRAGMA foreign_keys = ON")
        conn.execute(f"PRAGMA busy_timeout = {int(busy_timeout_s * 1000)}")
        conn.execute(f"PRAGMA synchronous = {synchronous}")
    except sqlite3.Error:
        conn.close()
        raise
    return conn


def writable(path: Path) -> bool:
    """True when this user may write the database file and create files beside it."""
    return os.access(path, os.W_OK) and os.access(path.parent, os.W_OK)


def read_only_uri(path: Path) -> str:
    """The SQLite URI of a read-only connection that writes nothing beside ``path``.

    ``mode=ro`` always. ``immutable=1`` (no lock, no ``-wal`` / ``-shm``) when nobody can be
    writing in WAL mode: the folder is not writable (no ``-wal`` can be created there), or the
    file is not writable and has no ``-wal``. Otherwise a writer may be at work and the
    connection reads through its ``-wal`` like any reader.
    """
    folder_writable = os.access(path.parent, os.W_OK)
    file_writable = os.access(path, os.W_OK)
    uri = path.resolve().as_uri() + "?mode=ro"
    if not folder_writable or (not file_writable and not wal_file(path).exists()):
        uri += "&immutable=1"
    return uri


def connect_read_only(path: Path, *, busy_timeout_s: float) -> sqlite3.Connection:
    """A read-only connection (see :func:`read_only_uri`) in autocommit mode."""
    conn = sqlite3.connect(read_only_uri(path), uri=True, timeout=busy_timeout_s,
                           isolation_level=None, check_same_thread=False)
    try:
        conn.execute("PRAGMA foreign_keys = ON")
        conn.execute(f"PRAGMA busy_timeout = {int(busy_timeout_s * 1000)}")
    except sqlite3.Error:
        conn.close()
        raise
    return conn


def enable_wal(conn: sqlite3.Connection, path: Path) -> None:
    """Switch the database to write-ahead logging (persistent in the file)."""
    mode = conn.execute("PRAGMA journal_mode = WAL").fetchone()[0]
    if str(mode).lower() != "wal":
        raise StoreError(f"calibration database {path}: the file system does not allow WAL "
                         f"journaling (journal mode stays {mode!r}). Way out: keep the database "
                         f"on a local disk, e.g. --db ~/calibration.db.")
