"""The PANS shell session against the simulated board (loopback port, virtual clock)."""

from __future__ import annotations

import numpy as np
import pytest

from app.errors import InputError, LinkError, ProtocolError
from app.link.pans import LecLine, LineBuffer, PansSession, classify_line
from app.link.transport import Link
from app.link.pans_sim import LoopbackLink, PansBoard, pans_id, wellformed

ANCHORS = [("022E", (0.0, 0.0, 2.5)), ("9280", (8.0, 0.0, 2.7)), ("DCAE", (8.0, 8.0, 2.5)),
           ("5431", (0.0, 8.0, 3.0)), ("A1B2", (4.0, 12.0, 2.8))]
NOISE_M = 0.03


def _session(board: PansBoard, **kw) -> tuple[PansSession, LoopbackLink]:
    port = LoopbackLink(board)
    return PansSession(port, clock=port.clock, **kw), port


def test_wake_opens_the_shell_from_api_mode():
    board = PansBoard(ANCHORS, [(2, 2, 1)])
    session, _ = _session(board)
    session.wake()
    assert board.in_shell
    assert session.command("apg")[0].startswith("apg:")


def test_wake_on_a_board_already_in_the_shell():
    board = PansBoard(ANCHORS, [(2, 2, 1)], in_shell=True)
    session, _ = _session(board)
    session.wake()
    assert session.anchor_position().quality == 0


def test_wake_stops_a_stream_left_running():
    board = PansBoard(ANCHORS, [(2, 2, 1)], in_shell=True, rate_hz=20)
    board.feed(b"lec\r", 0.0)
    board.take_output(1.0)  # lines nobody read
    session, port = _session(board)
    port._now = 1.0
    session.wake()
    assert not board.streaming and not session.streaming
    assert session.anchor_position().x_mm == 0  # the shell answers again


def test_no_prompt_within_the_timeout_says_what_was_received():
    board = PansBoard(ANCHORS, [(2, 2, 1)], silent=True)
    session, port = _session(board, timeout_s=2.0)
    with pytest.raises(LinkError, match=r"no 'dwm>' prompt .* within 2 s; received nothing"):
        session.wake()
    assert port.clock() >= 2.0
    board = PansBoard(ANCHORS, [(2, 2, 1)], shell=False)
    session, _ = _session(board, timeout_s=2.0)
    with pytest.raises(LinkError, match=r"received \d+ bytes, ending b'@\\x01\\x01"):
        session.wake()


def test_aps_sets_the_position_and_apg_reads_it_back():
    board = PansBoard(ANCHORS, [(2, 2, 1)])
    session, _ = _session(board)
    session.wake()
    session.set_anchor_position(12_345, -678, 2_950)
    assert board.position_mm == (12_345, -678, 2_950)
    pos = session.anchor_position()
    assert (pos.x_mm, pos.y_mm, pos.z_mm, pos.quality) == (12_345, -678, 2_950, 100)
    assert pos.position_m == (12.345, -0.678, 2.95)


def test_aps_takes_whole_millimetres_only():
    session, _ = _session(PansBoard(ANCHORS, [(2, 2, 1)]))
    session.wake()
    with pytest.raises(InputError, match="millimetre"):
        session.set_anchor_position(1.5, 0, 0)
    with pytest.raises(InputError):
        session.set_anchor_position(2**31, 0, 0)


class ScriptedPort(Link):
    """A shell that answers command lines with fixed text (echo optional), virtual time."""

    open = close = lambda self: None
    is_open = True

    def __init__(self, replies: dict[str, str], echo: bool = True) -> None:
        self.replies, self.echo = replies, echo
        self.now = 0.0
        self._rx = bytearray(b"dwm> ")
        self._line = bytearray()
        self.name = "scripted"

    def clock(self) -> float:
        return self.now

    def send(self, data: bytes) -> None:
        for b in data:
            if b != 13:
                self._line.append(b)
                continue
            cmd = self._line.decode()
            self._line.clear()
            if self.echo:
                self._rx += cmd.encode() + b"\r\n"
            self._rx += self.replies.get(cmd, "").encode() + b"dwm> "

    def read(self, timeout: float) -> bytes:
        if not self._rx:
            self.now += timeout
        out = bytes(self._rx)
        self._rx.clear()
        return out


def test_a_refused_aps_is_a_protocol_error_with_the_reply():
    port = ScriptedPort({"aps 1 2 3": "aps: err\r\n"})
    session = PansSession(port, clock=port.clock)
    with pytest.raises(ProtocolError, match="refused 'aps 1 2 3': 'aps: err'"):
        session.set_anchor_position(1, 2, 3)


def test_a_shell_without_echo_still_answers_after_a_quiet_prompt():
    port = ScriptedPort({"apg": "apg: x: 10 y: 20 z: 30 qf: 100\r\n"}, echo=False)
    port._rx.clear()
    session = PansSession(port, clock=port.clock, quiet_s=0.3)
    assert session.anchor_position().position_m == (0.01, 0.02, 0.03)
    assert port.now >= 0.3


def test_a_command_without_reply_times_out_with_what_was_received():
    port = ScriptedPort({})
    port.send = lambda data: None  # a board that stopped listening
    session = PansSession(port, clock=port.clock, timeout_s=1.0)
    with pytest.raises(LinkError, match="no reply to 'apg' .* within 1 s"):
        session.command("apg")


def _stream(board: PansBoard, seconds: float, **kw):
    session, _ = _session(board)
    session.wake()
    items = list(session.stream(seconds, **kw))
    return session, items


def test_stream_yields_true_distances_and_counts_exactly_the_damaged_lines():
    board = PansBoard(ANCHORS, [(2, 2, 1), (6, 3, 1.2), (4, 9, 0.9)], dwell_s=1.0, move_s=0.5,
                      rate_hz=50, noise_m=NOISE_M, corrupt_fraction=0.3, seed=11)
    session, items = _stream(board, 4.0)
    sent = board.records
    assert len(sent) > 150
    assert session.stats.rejected == board.count("detectable") > 30
    assert session.stats.accepted == board.count("intact") + board.count("harmless")
    accepted = [i.line for i in items if i.line is not None]
    truth = [r for r in sent if r.status != "detectable"]
    assert len(accepted) == len(truth)
    for line, rec in zip(accepted, truth):  # same order: the i-th good line is the i-th sent
        assert {a.anchor_id for a in line.anchors} == set(rec.true_distances_m)
        for a in line.anchors:
            assert abs(a.distance_m - rec.true_distances_m[a.anchor_id]) < 5 * NOISE_M + 0.005
    assert not board.streaming
    assert session.anchor_position().quality == 0  # shell usable after the stream


def test_stream_time_stamps_follow_the_board_rate():
    board = PansBoard(ANCHORS, [(2, 2, 1)], rate_hz=20)
    _, items = _stream(board, 2.0)
    times = np.array([i.time_s for i in items])
    assert np.all(np.diff(times) >= 0)
    assert abs(len(items) - 40) <= 2
    assert abs(np.median(np.diff(times)) - 0.05) < 0.01


def test_should_stop_and_an_abandoned_stream_both_leave_the_board_quiet():
    board = PansBoard(ANCHORS, [(2, 2, 1)], rate_hz=20)
    session, items = _stream(board, 100.0, should_stop=lambda: len(board.records) >= 10)
    assert 10 <= len(items) <= 12 and not board.streaming
    gen = session.stream(100.0)
    next(gen)
    gen.close()
    assert not board.streaming and not session.streaming


def test_lines_without_pos_and_without_anchors_in_range():
    board = PansBoard(ANCHORS, [(2, 2, 1), (500, 500, 1)], dwell_s=0.5, move_s=0.0, rate_hz=10,
                      report_position=False)
    _, items = _stream(board, 1.5)
    lines = [i.line for i in items]
    assert all(isinstance(x, LecLine) and x.tag_position_m is None for x in lines)
    assert len(lines[0].anchors) == 4 and lines[-1].anchors == ()


def test_parser_and_the_simulators_own_format_check_agree_on_every_corruption():
    """Differential check: the board's regular expression and the parser, many lines."""
    board = PansBoard(ANCHORS, [(2, 2, 1), (6, 3, 1.2), (4, 9, 0.9)], rate_hz=50,
                      corrupt_fraction=1.0, seed=5, in_shell=True)
    board.feed(b"lec\r", 0.0)
    buf = LineBuffer()
    lines = buf.feed(board.take_output(60.0))[1:]  # after the echo of lec
    assert len(lines) == len(board.records) > 2000
    kinds = {r.kind for r in board.records}
    assert kinds == {"truncate", "drop", "noise", "merge", "count", "number", "id"}
    for text, rec in zip(lines, board.records):
        got = classify_line(text)
        assert (isinstance(got, LecLine)) == (rec.status != "detectable"), (text, rec.kind)
        assert (wellformed(text) is None) == (rec.status == "detectable")


def test_site_device_ids_become_stable_four_digit_pans_ids():
    assert pans_id("022e") == "022E"
    assert pans_id("A1") == pans_id("A1") != pans_id("A2")
    assert len(pans_id("A1")) == 4 and int(pans_id("A1"), 16) >= 0
