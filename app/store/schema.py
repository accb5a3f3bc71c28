"""Schema migrations of the calibration database: ``calibration_db/NNNN_name.sql``.

``PRAGMA user_version`` is the number of the last migration applied. Pending migrations run
in one transaction (all or nothing); an existing database is copied beside itself with the
sqlite3 backup API first. Applied migration files are never edited: changes are new files.
"""

from __future__ import annotations

import hashlib
import json
import logging
import re
import sqlite3
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable

from app.errors import StoreError
from app.resources import CALIBRATION_DB

log = logging.getLogger(__name__)

#: ``PRAGMA application_id`` of a uwbc calibration database: "UWBC" in ASCII.
APPLICATION_ID = 0x55574243

_FILE_RE = re.compile(r"^(\d{4})_([a-z0-9_]+)\.sql$")


@dataclass(frozen=True)
class Migration:
    """One numbered schema step."""

    version: int
    name: str
    sql: str


def load_migrations(folder: Path = CALIBRATION_DB) -> tuple[Migration, ...]:
    """The migration files of ``folder`` in order; they must be numbered 1, 2, 3 ... without gaps."""
    found = []
    for p in sorted(folder.glob("*.sql")):
        m = _FILE_RE.match(p.name)
        if not m:
            raise RuntimeError(f"migration file {p} is not named NNNN_name.sql")
        found.append(Migration(int(m.group(1)), m.group(2), p.read_text(encoding="utf-8")))
    found.sort(key=lambda mig: mig.version)
    for expected, mig in enumerate(found, start=1):
        if mig.version != expected:
            raise RuntimeError(f"migrations in {folder} skip from {expected - 1} to {mig.version}")
    if not found:
        raise RuntimeError(f"no migration files in {folder}")
    return tuple(found)


def head_version(folder: Path = CALIBRATION_DB) -> int:
    """Schema version this code creates and supports."""
    return load_migrations(folder)[-1].version


def split_statements(sql: str) -> list[str]:
    """Split a script into complete SQL statements (semicolons inside strings and triggers kept)."""
    statements, buf = [], ""
    for piece in sql.split(";"):
        buf += piece + ";"
        if sqlite3.complete_statement(buf):
            if _has_code(buf):
                statements.append(buf.strip())
            buf = ""
    if _has_code(buf[:-1]):
        raise RuntimeError(f"unterminated SQL statement in migration: {buf.strip()[:60]!r}")
    return statements


def _has_code(text: str) -> bool:
    for line in text.splitlines():
        code = line.split("--", 1)[0].strip().strip(";").strip()
        if code:
            return True
    return False


def seed_bias_defaults(conn: sqlite3.Connection) -> None:
    """Fill ``bias_defaults`` from the shipped ``rssi_bias_defaults.json`` (paper eq. 8 a1..a4)."""
    doc = json.loads((CALIBRATION_DB / "rssi_bias_defaults.json").read_text(encoding="utf-8"))
    rows = [(r["band"], int(r["prf_mhz"]), float(r["a1"]), float(r["a2"]), float(r["a3"]),
             float(r["a4"]), str(doc.get("source", "shipped defaults")))
            for r in doc["coefficients"]]
    conn.executemany("INSERT OR REPLACE INTO bias_defaults (band, prf_mhz, a1, a2, a3, a4, source) "
                     "VALUES (?, ?, ?, ?, ?, ?, ?)", rows)


#: Python steps run right after the SQL of a migration, in the same transaction.
POST_STEPS: dict[int, Callable[[sqlite3.Connection], None]] = {1: seed_bias_defaults}


def user_version(conn: sqlite3.Connection) -> int:
    """``PRAGMA user_version`` of the main database."""
    return int(conn.execute("PRAGMA user_version").fetchone()[0])


def apply_migrations(conn: sqlite3.Connection, migrations: tuple[Migration, ...],
                     path: Path | str = "database",
                     post_steps: dict[int, Callable[[sqlite3.Connection], None]] | None = None
                     ) -> tuple[int, int]:
    """Apply every pending migration in one write transaction.

    The connection must be in autocommit mode (``isolation_level=None``). The version is read
    again inside the transaction, so two programs upgrading at once do the work only once.

    Returns
    -------
    (old_version, new_version)
    """
    steps = POST_STEPS if post_steps is None else post_steps
    head = migrations[-1].version
    conn.execute("BEGIN IMMEDIATE")
    try:
        old = user_version(conn)
        if old > head:
            raise StoreError(f"calibration database {path} has schema version {old}, newer than "
                             f"version {head} that this uwbc supports")
        # Later migrations may rebuild tables; foreign keys are checked once, at the end.
        conn.execute("PRAGMA defer_foreign_keys = ON")
        for mig in migrations:
            if mig.version <= old:
                continue
            log.info("applying migration %04d_%s to %s", mig.version, mig.name, path)
            for stmt in split_statements(mig.sql):
                conn.execute(stmt)
            if mig.version in steps:
                steps[mig.version](conn)
        if old < head:
            bad = conn.execute("PRAGMA foreign_key_check").fetchmany(1)
            if bad:
                raise StoreError(f"calibration database {path}: migration to version {head} "
                                 f"breaks a reference ({bad[0][0]} row {bad[0][1]}); not applied")
            conn.execute(f"PRAGMA user_version = {int(head)}")
        conn.execute("COMMIT")
    except BaseException:
        if conn.in_transaction:
            conn.execute("ROLLBACK")
        raise
    return old, head


def backup_path(path: Path, old_version: int) -> Path:
    """``NAME.v<old>.<UTC timestamp>.bak`` beside the database."""
    stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S.%fZ")
    return path.with_name(f"{path.name}.v{old_version}.{stamp}.bak")


def backup_database(conn: sqlite3.Connection, path: Path, old_version: int) -> Path:
    """Copy the open database (committed state, WAL included) to a backup file beside it.

    One backup per source schema version and content: when a backup of ``old_version`` with
    the same content already exists (a migration that failed and is retried), it is reused
    instead of writing another full copy. A backup is never deleted or overwritten.
    """
    same = _identical_backup(conn, path, old_version)
    if same is not None:
        log.info("%s (schema version %d) is unchanged since its backup %s; reusing it",
                 path, old_version, same)
        return same
    target = backup_path(path, old_version)
    dest = sqlite3.connect(str(target))
    try:
        conn.backup(dest)
        dest.execute("PRAGMA journal_mode = DELETE")  # a backup is one self-contained file
    finally:
        dest.close()
    log.info("backed up %s (schema version %d) to %s", path, old_version, target)
    return target


def content_digest(conn: sqlite3.Connection) -> str:
    """SHA-256 of a database's content: schema version, schema SQL and every table's rows.

    Independent of the file's layout (page order, journal mode, change counters), so a backup
    and the database it was copied from have the same digest while they hold the same data.
    """
    h = hashlib.sha256()
    h.update(f"user_version={user_version(conn)};".encode())
    objects = conn.execute("SELECT type, name, tbl_name, sql FROM sqlite_schema "
                           "ORDER BY type, name").fetchall()
    for obj in objects:
        h.update(repr(obj).encode())
        if obj[0] == "table":
            quoted = obj[1].replace('"', '""')
            for row in conn.execute(f'SELECT * FROM "{quoted}"'):  # b-tree (key) order
                h.update(repr(row).encode())
    return h.hexdigest()


def _identical_backup(conn: sqlite3.Connection, path: Path, old_version: int) -> Path | None:
    """An existing backup of ``path`` at ``old_version`` holding exactly its content, or None."""
    prefix = f"{path.name}.v{old_version}."
    pages = conn.execute("PRAGMA page_count").fetchone()[0]
    size = pages * conn.execute("PRAGMA page_size").fetchone()[0]
    candidates = [b for b in backups_of(path) if b.name.startswith(prefix) and b.stat().st_size == size]
    if not candidates:
        return None
    digest = content_digest(conn)
    for b in candidates:
        try:
            other = sqlite3.connect(b.resolve().as_uri() + "?mode=ro&immutable=1", uri=True)
        except sqlite3.Error:
            continue
        try:
            if content_digest(other) == digest:
                return b
        except sqlite3.Error as exc:  # a damaged backup is never reused
            log.warning("backup %s cannot be read (%s); writing a new one", b, exc)
        finally:
            other.close()
    return None


def backups_of(path: Path) -> list[Path]:
    """Backups made of ``path``, newest first."""
    found = [p for p in path.parent.glob(f"{glob_escape(path.name)}.v*.bak") if p.is_file()]
    return sorted(found, key=lambda p: (p.stat().st_mtime, p.name), reverse=True)


def glob_escape(text: str) -> str:
    """Escape glob metacharacters of a literal file name."""
    return re.sub(r"([*?\[])", r"[\1]", text)
