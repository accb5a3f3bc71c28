"""``uwbc pans-record`` end to end: a simulated PANS tag on a real pseudo-terminal."""

from __future__ import annotations

import csv
import os
import re
import subprocess
import sys
import time
from collections import defaultdict

import numpy as np
import pytest

from app.commands.pans_record import HEADER, split_stops
from app.link.pans import BAUDRATE, AnchorRange, LecLine, PansSession
from app.link.pans_sim import PansBoard
from app.link.sim.ptyport import PtyServer
from app.link.transport import SerialLink
from tests.helpers import ROOT, run_uwbc

ANCHORS = [("022E", (0.0, 0.0, 2.5)), ("9280", (8.0, 0.0, 2.7)), ("DCAE", (8.0, 8.0, 2.5)),
           ("5431", (0.0, 8.0, 3.0))]
NOISE_M, POS_NOISE_M = 0.03, 0.05


def _truth(point) -> dict[str, float]:
    return {i: float(np.linalg.norm(np.subtract(p, point))) for i, p in ANCHORS}


def _summary(stdout: str) -> tuple[int, int]:
    m = re.search(r"(\d+) accepted, (\d+) rejected", stdout)
    assert m, stdout
    return int(m.group(1)), int(m.group(2))


def _read(path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        assert tuple(reader.fieldnames) == HEADER
        return list(reader)


def test_recorded_distances_match_the_simulated_truth_and_rejections_are_counted(tmp_path):
    tag = (2.0, 3.0, 1.1)
    board = PansBoard(ANCHORS, [tag], rate_hz=50, noise_m=NOISE_M, pos_noise_m=POS_NOISE_M,
                      corrupt_fraction=0.15, seed=7)
    out = tmp_path / "ranges.csv"
    with PtyServer(board) as server:
        proc = run_uwbc("pans-record", server.path, "--seconds", "2", "-o", out)
    assert proc.returncode == 0, proc.stderr
    accepted, rejected = _summary(proc.stdout)
    assert rejected == board.count("detectable") > 0
    assert accepted == board.count("intact") + board.count("harmless") > 50
    rows = _read(out)
    assert len(rows) == 4 * accepted
    truth = _truth(tag)
    by_anchor = defaultdict(list)
    for r in rows:
        assert r["to"] == "T1"
        by_anchor[r["from"]].append(float(r["range_m"]))
        assert abs(float(r["range_m"]) - truth[r["from"]]) < 5 * NOISE_M + 0.005
        for axis, v in zip("xyz", tag):
            assert abs(float(r[f"tag_{axis}"]) - v) < 5 * POS_NOISE_M + 0.005
    assert set(by_anchor) == set(truth)
    for anchor, ranges in by_anchor.items():
        assert abs(np.mean(ranges) - truth[anchor]) < 4 * NOISE_M / np.sqrt(len(ranges)) + 0.003
    times = [float(r["time_s"]) for r in rows]
    # the stop must come back within --timeout (3 s) or the command fails
    assert times == sorted(times) and 0 <= times[0] and times[-1] < 2 + 3 + 1


def test_split_stops_gives_one_tag_id_per_stationary_segment(tmp_path):
    path = [(2.0, 2.0, 1.0), (6.0, 3.0, 1.2), (4.0, 6.5, 0.9)]
    board = PansBoard(ANCHORS, path, dwell_s=1.0, move_s=0.4, rate_hz=40, noise_m=NOISE_M,
                      corrupt_fraction=0.1, seed=3)
    out = tmp_path / "stops.csv"
    with PtyServer(board) as server:
        # the path ends 2.8 s into the stream; 4.5 s leave the last stop time to fill
        proc = run_uwbc("pans-record", server.path, "--seconds", "4.5", "-o", out,
                        "--tag", "X", "--split-stops", "0.25", "--min-stop-lines", "10")
    assert proc.returncode == 0, proc.stderr
    assert re.search(r"3 tag stops, [1-9]\d* lines while moving not written", proc.stdout)
    rows = _read(out)
    stops = defaultdict(lambda: defaultdict(list))
    for r in rows:
        stops[r["to"]][r["from"]].append(float(r["range_m"]))
    assert sorted(stops) == ["X_1", "X_2", "X_3"]
    for k, point in enumerate(path, start=1):
        truth = _truth(point)
        for anchor, ranges in stops[f"X_{k}"].items():
            assert abs(np.median(ranges) - truth[anchor]) < 0.02
            # the first and last lines of a stop may be taken while the tag starts to move
            assert max(abs(np.subtract(ranges, truth[anchor]))) < 0.25 + 5 * NOISE_M


def test_a_port_that_cannot_be_opened_is_exit_3_in_one_line(tmp_path):
    proc = run_uwbc("pans-record", tmp_path / "ttyUSB9", "--seconds", "1", "-o", tmp_path / "r.csv")
    assert proc.returncode == 3
    assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr
    assert proc.stderr.startswith(f"uwbc pans-record: {tmp_path / 'ttyUSB9'}: cannot open the port (")
    assert not (tmp_path / "r.csv").exists()


@pytest.mark.parametrize("board_kw, received", [
    ({"silent": True}, "received nothing"),
    ({"shell": False}, r"received \d+ bytes, ending b'@\\x01\\x01"),
])
def test_no_prompt_within_the_timeout_is_exit_3_with_what_was_received(tmp_path, board_kw, received):
    board = PansBoard(ANCHORS, [(2, 2, 1)], **board_kw)
    with PtyServer(board) as server:
        proc = run_uwbc("pans-record", server.path, "--seconds", "1", "--timeout", "1",
                        "-o", tmp_path / "r.csv")
    assert proc.returncode == 3
    assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr
    assert re.search(rf"no 'dwm>' prompt from {re.escape(server.path)} within 1 s; {received}",
                     proc.stderr), proc.stderr


def test_a_board_that_sends_no_lines_is_exit_3(tmp_path):
    board = PansBoard(ANCHORS, [(2, 2, 1)], rate_hz=0.01)
    with PtyServer(board) as server:
        proc = run_uwbc("pans-record", server.path, "--seconds", "0.5", "-o", tmp_path / "r.csv")
    assert proc.returncode == 3
    assert "no lec lines" in proc.stderr and proc.stderr.count("\n") == 1


@pytest.mark.parametrize("args, message", [
    (["--seconds", "0"], "--seconds must be positive"),
    (["--seconds", "1", "--split-stops", "-1"], "--split-stops must be a positive"),
    (["--seconds", "1", "--tag", "a,b"], "--tag"),
])
def test_bad_options_are_exit_2_before_the_port_is_touched(tmp_path, args, message):
    board = PansBoard(ANCHORS, [(2, 2, 1)])
    with PtyServer(board) as server:
        proc = run_uwbc("pans-record", server.path, *args, "-o", tmp_path / "r.csv")
    assert proc.returncode == 2 and message in proc.stderr
    assert proc.stderr.count("\n") == 1
    assert not board.in_shell


def test_a_missing_output_folder_is_exit_2_before_recording(tmp_path):
    board = PansBoard(ANCHORS, [(2, 2, 1)])
    with PtyServer(board) as server:
        proc = run_uwbc("pans-record", server.path, "--seconds", "1", "-o", tmp_path / "no" / "r.csv")
    assert proc.returncode == 2 and "does not exist" in proc.stderr
    assert not board.in_shell


def test_session_over_the_pseudo_terminal_sets_and_reads_the_position():
    board = PansBoard(ANCHORS, [(2, 2, 1)])
    with PtyServer(board) as server:
        port = SerialLink(server.path, baudrate=BAUDRATE)
        port.open()
        try:
            session = PansSession(port, name=server.path)
            session.wake()
            session.set_anchor_position(1500, 2500, 2750)
            assert session.anchor_position().position_m == (1.5, 2.5, 2.75)
        finally:
            port.close()


def _line(*distances: float) -> LecLine:
    return LecLine(tuple(AnchorRange(f"AN{k}", f"000{k}", (0.0, 0.0, 0.0), d)
                         for k, d in enumerate(distances)))


def test_split_stops_keeps_a_spike_and_drops_the_walk():
    still_a = [_line(3.0 + 0.01 * (i % 3), 5.0) for i in range(12)]
    spike = [_line(3.9, 5.0)]  # one NLOS reading: not a move
    walk = [_line(3.0 + 0.5 * i, 5.0 - 0.4 * i) for i in range(1, 6)]
    still_b = [_line(6.0, 3.0 - 0.01 * (i % 2)) for i in range(12)]
    empty = [LecLine(())]
    lines = still_a[:6] + spike + still_a[6:] + walk + empty + still_b
    got = split_stops(lines, tol_m=0.25, min_lines=10)
    assert got[:13] == [0] * 13  # the spike stays in the first stop
    assert got[13:19] == [None] * 6  # walk and the line without anchors
    assert got[19:] == [1] * 12


def test_a_board_lost_mid_recording_keeps_what_was_recorded(tmp_path):
    board = PansBoard(ANCHORS, [(2.0, 3.0, 1.1)], rate_hz=50)
    out = tmp_path / "r.csv"
    with PtyServer(board) as server:
        proc = subprocess.Popen(
            [sys.executable, "-m", "app", "pans-record", server.path, "--seconds", "120",
             "-o", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})
        try:
            deadline = time.monotonic() + 120
            while len(board.records) < 25:  # wait on the condition, not on a sleep
                assert proc.poll() is None and time.monotonic() < deadline, proc.stderr
                time.sleep(0.05)
        except BaseException:
            proc.kill()
            raise
    # the pseudo-terminal is gone, as if the USB cable had been pulled
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 3, stderr
    # the shared transport's words for a vanished port (app.link.transport.SerialLink)
    assert stderr.count("\n") == 1 and re.search(r"(device disconnected|read failed)", stderr)
    accepted, _ = _summary(stdout)
    assert accepted >= 20
    assert len(_read(out)) == 4 * accepted
