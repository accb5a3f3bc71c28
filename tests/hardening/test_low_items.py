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


# --- listing a database the user may not write -----------------------------------------------
def _deny_writes_under(monkeypatch, folder):
    """Permission bits do not bind root: make the app see ``folder`` as not writable too."""
    if os.geteuid() != 0:
        return
    real = os.access

    def access(path, mode, *a, **kw):
        p = os.path.abspath(os.fspath(path))
        if mode & os.W_OK and (p == str(folder) or p.startswith(str(folder) + os.sep)):
            return False
        return real(path, mode, *a, **kw)

    monkeypatch.setattr(os, "access", access)


def _snapshot(folder):
    """What a read-only listing must leave exactly as it was: names, bytes, folder mtime."""
    return (os.stat(folder).st_mtime_ns,
            {p.name: p.read_bytes() for p in sorted(folder.iterdir())})


@pytest.fixture
def fleet_db(tmp_path):
    folder = tmp_path / "fleet"
    folder.mkdir()
    path = folder / "cal.db"
    with CalibrationStore(path) as store:
        store.upsert_device("70B3D5B1E0000001", short_id="A1", role="anchor")
        store.upsert_device("70B3D5B1E0000002", short_id="A2", role="anchor")
    yield folder, path
    os.chmod(folder, 0o755)
    if path.exists():
        os.chmod(path, 0o644)


def _listed_ids(out):
    import csv

    return sorted(r["id"] for r in csv.DictReader(out.splitlines()))


def test_low_listing_a_read_only_database_creates_nothing_beside_it(fleet_db, monkeypatch):
    folder, path = fleet_db
    os.chmod(path, stat.S_IRUSR | stat.S_IRGRP | stat.S_IROTH)
    _deny_writes_under(monkeypatch, path)
    before = _snapshot(folder)
    rc, out, err = call_uwbc("devices", "--csv", "--db", path)
    assert rc == 0, err
    assert _listed_ids(out) == ["A1", "A2"]
    assert _snapshot(folder) == before  # no -wal / -shm, not even for a moment


def test_low_a_database_in_a_read_only_folder_is_listed_and_exported(fleet_db, tmp_path,
                                                                      monkeypatch):
    folder, path = fleet_db
    os.chmod(folder, 0o555)
    _deny_writes_under(monkeypatch, folder)
    before = _snapshot(folder)
    rc, out, err = call_uwbc("devices", "--csv", "--db", path)
    assert rc == 0, err
    assert _listed_ids(out) == ["A1", "A2"]
    export = tmp_path / "fleet.json"
    rc, _, err = call_uwbc("devices", "--export", export, "--db", path)
    assert rc == 0, err
    import json

    assert sorted(d["short_id"] for d in json.loads(export.read_text())["devices"]) == ["A1", "A2"]
    assert _snapshot(folder) == before


def test_low_an_older_schema_in_a_read_only_folder_is_listed_without_changing_it(tmp_path,
                                                                                  monkeypatch):
    from tests.store.test_migrations import make_fixture

    folder = tmp_path / "old"
    folder.mkdir()
    path = folder / "v1.db"
    make_fixture(path, 1)  # device A1 at schema version 1
    os.chmod(folder, 0o555)
    try:
        _deny_writes_under(monkeypatch, folder)
        before = _snapshot(folder)
        rc, out, err = call_uwbc("devices", "--csv", "--db", path)
        assert rc == 0, err
        assert _listed_ids(out) == ["A1"]
        assert _snapshot(folder) == before
        conn = sqlite3.connect(f"file:{path}?mode=ro&immutable=1", uri=True)
        assert conn.execute("PRAGMA user_version").fetchone()[0] == 1  # not migrated
        conn.close()
    finally:
        os.chmod(folder, 0o755)


# --- record when the simulator (every device) dies --------------------------------------------
def _wait_for(cond, timeout_s, what):
    import time

    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


def test_low_record_stops_with_exit_3_when_every_port_is_gone_and_keeps_the_recording(tmp_path):
    import csv
    import signal
    import subprocess
    import sys

    from app.resources import DEMO_SITE
    from tests.helpers import ROOT

    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    ports = tmp_path / "ports.txt"
    sim_log, rec_log = tmp_path / "simulate.log", tmp_path / "record.log"
    db, out = tmp_path / "cal.db", tmp_path / "ex.csv"
    with sim_log.open("w") as fh:
        sim = subprocess.Popen([sys.executable, "-m", "app", "simulate", str(DEMO_SITE),
                                "--ports-file", str(ports), "--port-dir", str(tmp_path / "dev")],
                               stdout=fh, stderr=fh, env=env)
    rec = None
    try:
        _wait_for(lambda: ports.exists() or sim.poll() is not None, 60, "the ports file")
        assert sim.poll() is None, sim_log.read_text()
        n_ports = len(ports.read_text().split("\n")) - 1
        with rec_log.open("w") as fh:
            rec = subprocess.Popen([sys.executable, "-m", "app", "record", "--ports-file",
                                    str(ports), "--seconds", "600", "-o", str(out), "--db", str(db)],
                                   stdout=fh, stderr=fh, env=env)
        _wait_for(lambda: f"ports {n_ports}/{n_ports}" in rec_log.read_text()
                  and " 0 exchanges" not in rec_log.read_text().splitlines()[-1]
                  or rec.poll() is not None, 90, "recording progress")
        assert rec.poll() is None, rec_log.read_text()
        sim.send_signal(signal.SIGKILL)  # every device gone at once, no goodbye
        sim.wait(30)
        rec.wait(120)  # far less than the 600 s asked for
    finally:
        for p in (rec, sim):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
    text = rec_log.read_text()
    last = text.strip().splitlines()[-1]
    assert rec.returncode == 3, text
    assert one_line_error(last) and "every port lost its device" in last, last
    assert str(out) in last
    with out.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert rows
    with CalibrationStore(db) as store:
        (session,) = store.sessions(kind="record")
        journaled = store.session_exchanges(session.id)
    assert session.ended_at is not None and session.meta["stopped"] == "every port lost"
    assert session.received == len(rows) and f"({len(rows)} rows)" in last
    assert journaled and session.meta["all_ports_lost_at_s"] < 600


# --- a large ranges CSV is read in bounded memory --------------------------------------------
def test_low_the_ranges_reader_needs_memory_for_its_arrays_not_for_the_text(tmp_path):
    """Peak memory of reading 30,000 rows stays near the arrays it returns (it was ~12x)."""
    import tracemalloc

    import numpy as np

    from app.core.topology.data import read_ranges

    rng = np.random.default_rng(3)
    true = rng.uniform(1.0, 30.0, 30_000)
    path = tmp_path / "ranges.csv"
    with path.open("w", encoding="utf-8") as fh:
        fh.write("from,to,range_m,std_m,rssi_dbm,note\n")
        for k, r in enumerate(true):
            fh.write(f"A{k % 8},T{k % 40},{r:.4f},{'0.05' if k % 3 == 0 else ''},"
                     f"{-80 - k % 20},some free text kept in a column the solver ignores\n")
    tracemalloc.start()
    try:
        data = read_ranges(str(path))
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    arrays = sum(a.nbytes for a in (data.from_index, data.to_index, data.range_m, data.std_m,
                                    data.rssi_dbm, data.lines))
    # the values are the file's, row by row
    assert data.n_rows == 30_000 and np.allclose(data.range_m, np.round(true, 4))
    assert data.lines[0] == 2 and data.lines[-1] == 30_001
    assert np.isnan(data.std_m[1]) and data.std_m[0] == 0.05 and data.rssi_dbm[21] == -81
    assert data.device_ids[data.from_index[9]] == "A1" and data.device_ids[data.to_index[41]] == "T1"
    assert peak < 2.5 * arrays + 1e6, (peak, arrays, path.stat().st_size)


def _whole_text_ranges(text, source):
    """The reader the streaming one replaced: every cell of the text parsed, then checked."""
    from app.core.topology.data import RANGE_COLUMNS, RangeData
    from app.core.files.tables import parse_csv

    t = parse_csv(text, RANGE_COLUMNS, source=source, what="ranges")
    m = len(t)
    nan = [float("nan")] * m
    return RangeData.from_rows(t["from"], t["to"], t["range_m"],
                               t["std_m"] if "std_m" in t else nan,
                               t["rssi_dbm"] if "rssi_dbm" in t else nan,
                               source=t.path, lines=t.lines)


def test_low_the_streaming_ranges_reader_agrees_with_the_whole_text_reader(tmp_path):
    """On generated damaged files: the same arrays, or both refuse naming the file."""
    import numpy as np
    from hypothesis import HealthCheck, given, settings

    from app.core.topology.data import read_ranges
    from tests.hardening import fuzzing

    path = tmp_path / "ranges.csv"

    @settings(max_examples=80, deadline=None, derandomize=True, database=None,
              suppress_health_check=list(HealthCheck))
    @given(text=fuzzing.strategy("csv_ranges"))
    def run(text):
        path.write_text(text, encoding="utf-8")
        try:
            old = _whole_text_ranges(text.lstrip("\ufeff"), str(path))
        except ValueError as exc:  # InputError
            old = exc
        try:
            new = read_ranges(str(path))
        except ValueError as exc:
            assert isinstance(old, Exception), (text, str(exc))
            assert one_line_error(str(exc)) and str(path) in str(exc)
            return
        assert not isinstance(old, Exception), (text, str(old))
        assert new.device_ids == old.device_ids
        for name in ("from_index", "to_index", "range_m", "std_m", "rssi_dbm", "lines"):
            assert np.array_equal(getattr(new, name), getattr(old, name), equal_nan=True), name

    run()


@pytest.mark.parametrize("data,where", [
    (b"from,to,range_m\nA1,A2,5.0\nA1,A3,\xff\n", "line 3: not a text"),
    (b"from,to,range_m\nA1,A2,5.0\nA1,A3,4\x00\n", "line 3: not a text"),
    (b"from,to,range_m\nA1,A2,5.0\nA1,A3\n", "row 2 (line 3), column 'range_m': row has 2 cells"),
    (b"from,to,range_m\nA1,A2,5.0\nA1,,4\n", "row 2 (line 3), column 'to': empty cell"),
    (b"", "empty file"),
])
def test_low_the_streaming_ranges_reader_names_file_row_line_and_column(tmp_path, data, where):
    from app.core.topology.data import read_ranges
    from app.errors import InputError

    path = tmp_path / "ranges.csv"
    path.write_bytes(data)
    with pytest.raises(InputError) as exc:
        read_ranges(str(path))
    assert one_line_error(str(exc.value)) and str(exc.value).startswith(f"{path}: ")
    assert where in str(exc.value)


def test_low_the_streaming_ranges_reader_drops_a_bom_and_keeps_line_numbers(tmp_path):
    from app.core.topology.data import read_ranges

    path = tmp_path / "ranges.csv"
    path.write_bytes(b"\xef\xbb\xbffrom,to,range_m,std_m\n\nA1,A2,5.0,\nA2,A3,4.5,0.1\n")
    data = read_ranges(str(path))
    assert data.device_ids == ("A1", "A2", "A3") and list(data.lines) == [3, 4]
    assert list(data.range_m) == [5.0, 4.5] and data.std_m[1] == 0.1
