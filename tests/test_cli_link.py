"""``uwbc simulate`` and ``uwbc record`` as a technician runs them, in subprocesses."""

from __future__ import annotations

import csv
import os
import signal
import sqlite3
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import pytest

from app.resources import DEMO_SITE
from app.store import CalibrationStore
from tests.helpers import ROOT, run_uwbc


def _wait(cond, timeout_s, what):
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cli")
    ports = tmp / "ports.txt"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    log = (tmp / "simulate.log").open("w")
    proc = subprocess.Popen([sys.executable, "-m", "app", "simulate", str(DEMO_SITE), "--ports-file", str(ports),
                             "--port-dir", str(tmp / "dev")], stdout=log, stderr=log, env=env)
    try:
        _wait(lambda: ports.exists() or proc.poll() is not None, 60, "the ports file")
        assert proc.poll() is None, (tmp / "simulate.log").read_text()
        yield tmp, ports, proc
    finally:
        log.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def test_simulate_prints_id_and_path_per_usb_device(simulated):
    tmp, ports, _ = simulated
    lines = ports.read_text().splitlines()
    assert [line.split()[0] for line in lines] == ["A1", "A2", "A3", "A4", "A5", "A6", "A7", "A8", "T1", "L1"]
    for line in lines:
        path = Path(line.split()[1])
        assert path.is_symlink() and path.parent == tmp / "dev"


def test_record_leaves_a_healthy_database_listing_every_usb_device(simulated):
    tmp, ports, _ = simulated
    out, db = tmp / "rec.csv", tmp / "rec.db"
    proc = run_uwbc("record", "--ports-file", ports, "--seconds", "3", "-o", out, "--db", db, timeout=120)
    assert proc.returncode == 0, proc.stderr
    progress = [line for line in proc.stderr.splitlines() if " exchanges " in line and "/s" in line]
    assert progress and all("lost 0" in line for line in progress)
    assert "lost 0 events" in proc.stderr.splitlines()[-1]
    with out.open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) > 500
    assert {"initiator", "responder", "time_s", "range_m", "rssi_dbm", "poll_tx", "final_rx"} <= set(rows[0])
    with CalibrationStore(db) as store:
        assert store.integrity_check() == ["ok"]
        assert store.journal_mode.lower() == "wal"
        assert store.schema_version >= 1
        (session,) = store.sessions(kind="record")
        assert session.lost == 0 and session.received == len(rows)
    listed = run_uwbc("devices", "--db", db, "--csv")
    assert listed.returncode == 0, listed.stderr
    ids = {r["id"] for r in csv.DictReader(listed.stdout.splitlines())}
    assert ids == {line.split()[0] for line in ports.read_text().splitlines()}


def test_record_selects_devices_of_the_ports_file_by_id(simulated):
    tmp, ports, _ = simulated
    out = tmp / "sel.csv"
    proc = run_uwbc("record", "A2", "L1", "--ports-file", ports, "--seconds", "1.5", "-o", out,
                    "--db", tmp / "sel.db", timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "from 2 port(s)" in proc.stderr.splitlines()[-1]
    with out.open() as fh:
        rows = list(csv.DictReader(fh))
    assert {r["reporter"] for r in rows} == {"A2", "L1"}
    # the listener relays the overheard Finals: exchanges A2 took no part in, marked over-the-air
    relayed = [r for r in rows if r["reporter"] == "L1"]
    assert all(r["over_air"] == "1" for r in relayed)
    assert any("A2" not in (r["initiator"], r["responder"]) for r in relayed)
    assert all(r["over_air"] == "0" for r in rows if r["reporter"] == "A2")


def test_record_continues_through_an_unplug(simulated):
    from app.link.sim import SimControl

    tmp, ports, _ = simulated
    ctl = SimControl(tmp / "dev" / "control.sock")
    db, out = tmp / "unplug.db", tmp / "unplug.csv"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    log = tmp / "unplug.log"
    with log.open("w") as fh:
        proc = subprocess.Popen([sys.executable, "-m", "app", "record", "--ports-file", str(ports), "--seconds", "7",
                                 "-o", str(out), "--db", str(db)], stdout=fh, stderr=fh, env=env)
    try:
        _wait(lambda: "exchanges" in log.read_text(), 60, "recording progress")
        t_unplug = time.monotonic()
        ctl.unplug("A3", seconds=1.0)
        proc.wait(120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    text = log.read_text()
    assert proc.returncode == 0, text
    assert time.monotonic() - t_unplug > 1.0
    with CalibrationStore(db) as store:
        (session,) = store.sessions(kind="record")
        rows = store.session_exchanges(session.id)
        links = [e for e in store.session_events(session.id) if e["kind"] == "link" and e["reporter"] == "A3"]
        seqs = sorted({r["seq"] for r in rows if r["reporter"] == "A3"}
                      | {e["seq"] for e in store.session_events(session.id)
                         if e["reporter"] == "A3" and e["seq"] is not None})
    assert [e["payload"]["connected"] for e in links] == [False, True]
    t_lost, t_back = links[0]["time_s"], links[1]["time_s"]
    a3 = [r["time_s"] for r in rows if r["reporter"] == "A3"]
    assert min(a3) < t_lost and max(a3) > t_back
    stats = ctl.request("stats", seqs=True)["devices"]["A3"]
    boot = stats["boot_count"]
    dropped = sum(1 for b, q in stats["dropped_seqs"] if b == boot and seqs[0] < q < seqs[-1])
    missing = (seqs[-1] - seqs[0] + 1) - len(seqs)
    assert missing == dropped  # the journal's gaps are exactly what the simulator dropped
    assert session.lost >= missing
    assert f"lost {session.lost} events" in text.splitlines()[-1]


def test_kill_9_during_a_recording_keeps_every_journaled_exchange(simulated):
    tmp, ports, _ = simulated
    db = tmp / "crash.db"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    log = tmp / "crash.log"
    with log.open("w") as fh:
        proc = subprocess.Popen([sys.executable, "-m", "app", "record", "--ports-file", str(ports), "--seconds",
                                 "120", "-o", str(tmp / "crash.csv"), "--db", str(db)],
                                stdout=fh, stderr=fh, env=env)

    def journaled():
        if not db.exists():
            return 0
        try:
            with sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=5) as c:
                return c.execute("SELECT count(*) FROM exchanges").fetchone()[0]
        except sqlite3.Error:
            return 0

    try:
        _wait(lambda: journaled() > 2000 or proc.poll() is not None, 120, "the journal to fill")
        assert proc.poll() is None, log.read_text()
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    assert not (tmp / "crash.csv").exists()  # the CSV comes at the end; the journal has the data
    with CalibrationStore(db) as store:
        assert store.integrity_check() == ["ok"]
        (session,) = store.sessions(kind="record")
        seqs = defaultdict(set)
        last_ex = defaultdict(int)
        for r in store.session_exchanges(session.id):
            seqs[r["reporter"]].add(r["seq"])
            last_ex[r["reporter"]] = max(last_ex[r["reporter"]], r["seq"])
        last_ev = defaultdict(int)
        for e in store.session_events(session.id):
            if e["seq"] is not None:
                seqs[e["reporter"]].add(e["seq"])
                last_ev[e["reporter"]] = max(last_ev[e["reporter"]], e["seq"])
    assert len(seqs) == 10
    for reporter, s in seqs.items():
        # Everything up to the last batch is there: no hole in the device's sequence.
        upto = min(last_ex[reporter], last_ev[reporter])
        first = min(s)
        missing = [q for q in range(first, upto + 1) if q not in s]
        assert not missing, (reporter, missing[:10])


def test_record_from_a_missing_port_is_exit_3_in_one_line(tmp_path):
    proc = run_uwbc("record", str(tmp_path / "ttyNOPE"), "--seconds", "1", "-o", tmp_path / "x.csv",
                    "--db", tmp_path / "x.db")
    assert proc.returncode == 3
    assert len(proc.stderr.strip().splitlines()) == 1 and "cannot open" in proc.stderr
    assert "Traceback" not in proc.stderr
    link = tmp_path / "dangling"
    link.symlink_to(tmp_path / "gone")
    (tmp_path / "gone").write_text("")
    proc = run_uwbc("record", str(link), "--seconds", "1", "-o", tmp_path / "x.csv", "--db", tmp_path / "x.db")
    assert proc.returncode == 3, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and "cannot open" in proc.stderr
    assert not (tmp_path / "x.csv").exists()


def test_record_bad_options_are_exit_2(tmp_path):
    proc = run_uwbc("record", "loop://", "--seconds", "0", "-o", tmp_path / "x.csv", "--db", tmp_path / "x.db")
    assert proc.returncode == 2 and "--seconds" in proc.stderr
    proc = run_uwbc("record", "loop://", "--seconds", "1", "-o", tmp_path / "no" / "x.csv")
    assert proc.returncode == 2 and "does not exist" in proc.stderr


def test_simulate_bad_site_is_exit_2_in_one_line(tmp_path):
    bad = tmp_path / "site.json"
    bad.write_text('{"devices": [{"id": "A1", "role": "anchor"}]}')
    proc = run_uwbc("simulate", bad)
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "position" in proc.stderr


def test_simulate_duration_and_speed(tmp_path):
    proc = run_uwbc("simulate", DEMO_SITE, "--duration", "1.5", "--speed", "4", "--port-dir", tmp_path / "d",
                    timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert len(proc.stdout.splitlines()) == 10
    assert not any((tmp_path / "d").glob("uwb-*"))
    bad = run_uwbc("simulate", DEMO_SITE, "--speed", "1000")
    assert bad.returncode == 2 and "speed" in bad.stderr


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_simulate_exits_cleanly_on_signals(tmp_path, sig):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    ports = tmp_path / "p.txt"
    proc = subprocess.Popen([sys.executable, "-m", "app", "simulate", str(DEMO_SITE), "--ports-file", str(ports)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    _wait(lambda: ports.exists() or proc.poll() is not None, 60, "the ports file")
    paths = [Path(line.split()[1]) for line in ports.read_text().splitlines()]
    assert all(p.exists() for p in paths)
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert out.splitlines() == ports.read_text().splitlines()
    assert not any(p.exists() for p in paths)
