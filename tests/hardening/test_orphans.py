"""Issue 13 item 2: kill -9 or SIGHUP of ``commission`` or the wizard leaves no process of ours.

Each test starts the real command, waits until its simulator child runs, kills the command
and then looks for every process it had started, by pid: none may be left after 2 s (a
zombie waiting for its reaper counts as ended: it runs no code and holds no port).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from app.workflow.simsite import FOLDER_PREFIX, OWNER_FILE, clean_stale_folders
from tests.hardening.common import DEMO_SITE, DEMO_SURVEY
from tests.helpers import ROOT

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")


def _children(pid: int) -> list[int]:
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(entry.name))
    return out


def _running(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state not in ("Z", "X")


def _start(args: list[str], tmp_path: Path) -> tuple[subprocess.Popen, list[int]]:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "QT_QPA_PLATFORM": "offscreen",
           "TMPDIR": str(tmp_path)}
    proc = subprocess.Popen([sys.executable, "-m", "app", *args], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, env=env, start_new_session=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        kids = [k for k in _children(proc.pid) if _running(k)]
        if kids and list(tmp_path.glob(f"{FOLDER_PREFIX}*/ports.txt")):
            return proc, kids
        assert proc.poll() is None, "the command ended before its simulator started"
        time.sleep(0.1)
    proc.kill()
    pytest.fail("the simulator did not start within 60 s")


#: The promise (issue: no process of ours 2 s after kill -9 or SIGHUP), also on a loaded machine.
ORPHAN_GRACE_S = 2.0


def _assert_all_gone(pids: list[int], tmp_path: Path) -> None:
    deadline = time.monotonic() + ORPHAN_GRACE_S
    while time.monotonic() < deadline and any(_running(p) for p in pids):
        time.sleep(0.05)
    left = [p for p in pids if _running(p)]
    for p in left:
        os.kill(p, signal.SIGKILL)  # do not leave them to the next test
    assert not left, f"processes still running {ORPHAN_GRACE_S:.0f} s after the kill: {left}"


COMMANDS = {
    "commission": lambda tmp: ["commission", "--simulate", str(DEMO_SITE), "--survey",
                               str(DEMO_SURVEY), "-o", str(tmp / "out"), "--db", str(tmp / "db.sqlite"),
                               "--speed", "4"],
    "wizard": lambda tmp: ["wizard", "--simulate", str(DEMO_SITE), "--autopilot", "--db",
                           str(tmp / "db.sqlite"), "--speed", "4"],
}


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGHUP])
@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_killing_the_command_leaves_no_process_of_ours(tmp_path, command, sig):
    proc, kids = _start(COMMANDS[command](tmp_path), tmp_path)
    proc.send_signal(sig)
    proc.wait(10)
    _assert_all_gone([proc.pid, *kids], tmp_path)
    # and the simulator's folder is gone too, now or at the next start
    clean_stale_folders(tmp_path)
    assert not list(tmp_path.glob(f"{FOLDER_PREFIX}*"))


def test_a_stale_folder_of_a_dead_owner_is_removed_at_the_next_start(tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f"{FOLDER_PREFIX}stale"
    (stale / "ports").mkdir(parents=True)
    (stale / OWNER_FILE).write_text(f"{dead.pid} {dead.pid}\n")
    alive = tmp_path / f"{FOLDER_PREFIX}alive"
    alive.mkdir()
    (alive / OWNER_FILE).write_text(f"{os.getpid()} 0\n")
    foreign = tmp_path / f"{FOLDER_PREFIX}foreign"  # no owner file: not ours to judge
    foreign.mkdir()
    assert clean_stale_folders(tmp_path) == [stale]
    assert not stale.exists() and alive.exists() and foreign.exists()


def test_the_simulators_messages_go_to_a_file_not_an_unread_pipe(tmp_path):
    """A pipe nobody reads fills after 64 KiB and then blocks the simulator in its next
    message (and with it every port): its stderr is a file in its folder."""
    from app.core.site.layout import load_site
    from app.workflow.simsite import SIM_LOG, SimulatedSite

    site = SimulatedSite(load_site(DEMO_SITE), speed=1.0, site_path=DEMO_SITE)
    try:
        site.start()
        pid = site._proc.pid
        target = os.readlink(f"/proc/{pid}/fd/2")
        assert target.endswith(SIM_LOG) and "pipe:" not in target, target
        assert Path(target).is_file()
        assert site.request("truth")["site"]["devices"]  # and it answers
    finally:
        site.close()
    assert not _running(pid)


@pytest.mark.parametrize("command", ["simulate", "commission"])
def test_a_burst_of_signals_stops_the_command_and_never_deadlocks_it(tmp_path, command):
    """SIGTERM from the owner and from the kernel, or Ctrl-C twice, can arrive while the
    first handler runs. A handler taking a lock (threading.Event.set) deadlocked on the
    second one: both threads waiting on that lock forever."""
    args = (["simulate", str(DEMO_SITE), "--port-dir", str(tmp_path / "ports")]
            if command == "simulate" else COMMANDS["commission"](tmp_path))
    env = {**os.environ, "PYTHONPATH": str(ROOT), "TMPDIR": str(tmp_path)}
    proc = subprocess.Popen([sys.executable, "-m", "app", *args], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, env=env, start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        ready = (lambda: (tmp_path / "ports").is_dir() and any((tmp_path / "ports").iterdir())) \
            if command == "simulate" else \
            (lambda: bool(list(tmp_path.glob(f"{FOLDER_PREFIX}*/ports.txt"))))
        while not ready():
            assert proc.poll() is None and time.monotonic() < deadline, "did not start"
            time.sleep(0.05)
        for _ in range(300):
            try:
                os.kill(proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                break
        proc.wait(20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
            pytest.fail("the command did not end within 20 s of the signals (deadlocked)")


def test_a_second_signal_inside_the_first_handler_does_not_block(tmp_path):
    """The nested case itself: the first handler is inside the stop (holding whatever the
    stop takes) when the second signal's handler runs on the same thread. The handlers the
    commands install take no lock, so the second one returns at once."""
    import threading

    from app.commands import SignalFlag
    from app.core.site.layout import load_site
    from app.link.sim import Simulator

    sim = Simulator(load_site(DEMO_SITE), tmp_path / "ports")
    flag = SignalFlag()
    done = threading.Event()

    def nested() -> None:
        with sim._stop._cond:       # the first handler, inside Event.set
            sim.stop_from_signal()  # the second, on the same thread
        flag.set(signal.SIGTERM, None)
        flag.set(signal.SIGTERM, None)
        done.set()

    t = threading.Thread(target=nested, daemon=True)
    t.start()
    assert done.wait(5), "the second handler blocked on the first one's lock"
    assert sim.stopping() and flag.is_set()
    sim.close()
    # what the handlers did before: Event.set inside Event.set blocks for good
    blocked, event = threading.Event(), threading.Event()

    def old_nested() -> None:
        with event._cond:
            event.set()
        blocked.set()

    threading.Thread(target=old_nested, daemon=True).start()
    assert not blocked.wait(0.5)
