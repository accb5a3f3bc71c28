"""Low items of the hardening issue: retried migrations, read-only listings, a recording whose
ports all die, and the memory of a large ranges CSV."""

from __future__ import annotations

import os
import shutil
import sqlite3
import stat

import pytest

from app.errors import StoreError
from app.store import CalibrationStore
from app.store import schema
from app.store.schema import backups_of, head_version
from tests.helpers import call_uwbc, one_line_error

HEAD = head_version()


# --- a failed migration retried: one backup per source version and content -------------------
def _broken_migrations(tmp_path):
    folder = tmp_path / "migrations"
    folder.mkdir()
    for p in schema.CALIBRATION_DB.glob("*.sql"):
        shutil.copy(p, folder)
    (folder / f"{HEAD + 1:04d}_broken.sql").write_text(
        "CREATE TABLE added_first (x INTEGER);\nINSERT INTO no_such_table VALUES (1);\n")
    return folder


def test_low_a_retried_failing_migration_reuses_its_backup(tmp_path):
    folder = _broken_migrations(tmp_path)
    path = tmp_path / "cal.db"
    with CalibrationStore(path) as store:
        for k in range(200):
            store.upsert_device(f"00000000000{k:05X}", short_id=f"B{k}")
    for _ in range(4):
        with pytest.raises(StoreError, match="no_such_table"):
            CalibrationStore(path, migrations_dir=folder)
    (backup,) = backups_of(path)
    assert backup.name.startswith(f"cal.db.v{HEAD}.")
    conn = sqlite3.connect(f"file:{backup}?mode=ro", uri=True)
    try:
        assert conn.execute("SELECT count(*) FROM devices").fetchone()[0] == 200
        assert conn.execute("PRAGMA user_version").fetchone()[0] == HEAD
    finally:
        conn.close()


def test_low_a_database_changed_between_retries_gets_a_backup_of_its_new_content(tmp_path):
    folder = _broken_migrations(tmp_path)
    path = tmp_path / "cal.db"
    with CalibrationStore(path) as store:
        store.upsert_device("00000000000000B2", short_id="B2")
    with pytest.raises(StoreError):
        CalibrationStore(path, migrations_dir=folder)
    with CalibrationStore(path) as store:  # the current code can still write to it
        store.upsert_device("00000000000000B3", short_id="B3")
    with pytest.raises(StoreError):
        CalibrationStore(path, migrations_dir=folder)
    with pytest.raises(StoreError):
        CalibrationStore(path, migrations_dir=folder)
    backups = backups_of(path)
    assert len(backups) == 2  # neither state of the data is lost; the retry reused the newer
    counts = []
    for b in backups:
        conn = sqlite3.connect(f"file:{b}?mode=ro", uri=True)
        counts.append(conn.execute("SELECT count(*) FROM devices").fetchone()[0])
        conn.close()
    assert counts == [2, 1]  # newest first
