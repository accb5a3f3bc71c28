"""A simulated site in its own process, and the simulated technician's hands.

``uwbc simulate`` runs in a child process (its own interpreter, so the simulated network
does not compete with the recording for one lock), with its ports and control socket in a
private folder. The control channel does what the technician does by hand on site: put two
devices a measured distance apart for the hardware-delay calibration (``place``), read the
laser meter (``laser``), mount a device back at its place (``move``), carry the tag to a
stop (``tag stop``). Everything else goes over the pseudo-terminals through the real serial
stack.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from app.core.site.layout import Site, load_site
from app.errors import InputError, LinkError
from app.link.discovery import read_ports_file
from app.link.sim.control import SimControl
from app.resources import ROOT, uwbc_command

log = logging.getLogger(__name__)

#: Seconds to wait for the simulator to announce its ports.
START_TIMEOUT_S = 30.0


#: Prefix of the simulator's private folders in the temporary directory.
FOLDER_PREFIX = "uwbc-site-"
#: File in such a folder with the owner's and the simulator's process ids.
OWNER_FILE = "owner.pid"
#: The simulator process's messages (its stderr), in its folder.
SIM_LOG = "simulator.log"
#: How much of that file a failed start shows [bytes].
LOG_TAIL_BYTES = 4096
_PR_SET_PDEATHSIG = 1


def _tail(path: Path) -> str:
    """The end of the simulator's log, stripped ("" when there is none)."""
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            f.seek(max(0, f.tell() - LOG_TAIL_BYTES))
            return f.read().decode(errors="replace").strip()
    except OSError:
        return ""


def _die_with_parent_preexec():
    """A preexec_fn asking Linux to SIGTERM the child when its parent dies (None elsewhere).

    Only from the main thread: the kernel ties the signal to the thread that forked, and a
    worker thread that ends would otherwise stop the simulator with it (the pipe still does).
    """
    if not sys.platform.startswith("linux") or threading.current_thread() is not threading.main_thread():
        return None
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        prctl = libc.prctl
    except (OSError, AttributeError):
        return None

    def preexec() -> None:
        prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)

    return preexec


def _alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def clean_stale_folders(tmp_dir: str | Path | None = None) -> list[Path]:
    """Remove simulator folders whose owner process is gone (killed before its clean-up).

    A simulator still running in such a folder (from a version without the lifeline) is
    stopped first, recognised by its command line naming the folder. Returns the folders
    removed.
    """
    removed = []
    base = Path(tmp_dir or tempfile.gettempdir())
    for folder in base.glob(FOLDER_PREFIX + "*"):
        try:
            if not folder.is_dir() or folder.is_symlink() or folder.stat().st_uid != os.getuid():
                continue
            owner_text = (folder / OWNER_FILE).read_text(encoding="ascii").split()
            owner, child = int(owner_text[0]), int(owner_text[1])
        except (OSError, ValueError, IndexError):
            continue
        if _alive(owner):
            continue
        if _alive(child) and _cmdline_names(child, folder):
            with contextlib.suppress(OSError):
                os.kill(child, signal.SIGTERM)
        shutil.rmtree(folder, ignore_errors=True)
        removed.append(folder)
        log.info("removed the stale simulator folder %s", folder)
    return removed


def _cmdline_names(pid: int, folder: Path) -> bool:
    try:
        args = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return False
    return os.fsencode(str(folder)) in args


class SimulatedSite:
    """The simulator of a site in a child process.

    Parameters
    ----------
    site : a parsed site, or the path of a site JSON file (it is checked here first, so a bad
        site is one clear InputError before anything starts).
    speed : simulated seconds per real second.
    """

    def __init__(self, site: Site | str | Path, speed: float = 1.0,
                 site_path: str | Path | None = None) -> None:
        if isinstance(site, Site):
            self.site = site
            self.site_path = Path(site_path if site_path is not None else site.source)
        else:
            self.site_path = Path(site)
            self.site = load_site(site)
        self.speed = float(speed)
        self._dir: Path | None = None
        self._proc: subprocess.Popen | None = None
        self._lifeline: int | None = None
        self.control: SimControl | None = None
        self.ports: dict[str, str] = {}

    def start(self) -> dict[str, str]:
        """Start the simulator; returns {device id: port path} of the USB devices.

        The child dies with this process however it ends (kill -9 and SIGHUP included): it
        watches the read end of a pipe whose only write end is held here, and on Linux it
        also gets SIGTERM from the kernel when its parent dies (PR_SET_PDEATHSIG). Folders
        left by a process that was killed before it could clean up are removed first.
        """
        clean_stale_folders()
        self._dir = Path(tempfile.mkdtemp(prefix=FOLDER_PREFIX))
        ports_file = self._dir / "ports.txt"
        sock = self._dir / "control.sock"
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(
            [str(ROOT)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p])}
        (self._dir / OWNER_FILE).write_text(f"{os.getpid()} 0\n", encoding="ascii")
        life_r, life_w = os.pipe()  # both ends non-inheritable; only life_r is passed on
        self._lifeline = life_w
        cmd = [*uwbc_command(), "simulate", str(self.site_path), "--port-dir",
               str(self._dir / "ports"), "--control", str(sock), "--ports-file", str(ports_file),
               "--speed", f"{self.speed:g}", "--parent-pipe", str(life_r),
               "--owned-dir", str(self._dir)]
        # The simulator's messages go to a file in its folder, not to a pipe: a pipe nobody
        # reads fills after 64 KiB and then blocks the simulator in its next message.
        log_path = self._dir / SIM_LOG
        try:
            with open(log_path, "wb") as err_file:
                self._proc = subprocess.Popen(
                    cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err_file,
                    env=env, start_new_session=True, pass_fds=(life_r,),
                    preexec_fn=_die_with_parent_preexec())
        except BaseException:
            os.close(life_w)
            self._lifeline = None
            shutil.rmtree(self._dir, ignore_errors=True)
            raise
        finally:
            os.close(life_r)
        (self._dir / OWNER_FILE).write_text(f"{os.getpid()} {self._proc.pid}\n", encoding="ascii")
        deadline = time.monotonic() + START_TIMEOUT_S
        while not (ports_file.exists() and sock.exists()):
            if self._proc.poll() is not None:
                err = _tail(log_path)
                self.close()
                raise InputError(err.splitlines()[-1] if err else "the simulator did not start")
            if time.monotonic() > deadline:
                self.close()
                raise LinkError(f"the simulator did not start within {START_TIMEOUT_S:g} s")
            time.sleep(0.05)
        self.control = SimControl(sock)
        self.ports = {c.device_id: c.path for c in read_ports_file(ports_file)}
        # The tag stays where it is until the technician carries it to a stop.
        if self.site.tag_path:
            for d in self.site.devices:
                if d.role == "tag":
                    self.tag_to_stop(d.id, 0)
        log.info("simulated site %s: %d USB ports (pid %d)", self.site.name, len(self.ports),
                 self._proc.pid)
        return dict(self.ports)

    @property
    def running(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    def close(self) -> None:
        """Stop the simulator (SIGTERM, then SIGKILL) and remove its folder; safe twice."""
        proc, self._proc = self._proc, None
        life, self._lifeline = getattr(self, "_lifeline", None), None
        if life is not None:
            os.close(life)  # the child sees end-of-file and stops by itself
        if proc is not None:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(10)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(5)
        self.control = None
        if self._dir is not None:
            shutil.rmtree(self._dir, ignore_errors=True)
            self._dir = None

    def __enter__(self) -> "SimulatedSite":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def request(self, cmd: str, **args) -> dict:
        """One control request (InputError when the simulator refuses it)."""
        if self.control is None:
            raise LinkError("the simulator is not running")
        return self.control.request(cmd, **args)

    # --- the technician's hands --------------------------------------------------------
    def place_pair(self, a: str, b: str, distance_m: float) -> None:
        """Put b ``distance_m`` from a with a clear line of sight."""
        self.request("place", a=a, b=b, distance_m=float(distance_m))

    def laser(self, a: str, b: str) -> float:
        """The laser meter's reading between a and b [m] (mm steps)."""
        return float(self.request("laser", a=a, b=b)["distance_m"])

    def mount(self, device_id: str) -> None:
        """Put a device back at its place in the site."""
        pos = self.site.device(device_id).position_m
        self.request("move", id=device_id, position=list(pos))

    def place_tag(self, tag: str, xyz_m) -> None:
        """Put the tag on a tape-measured point (x, y, z) [m] and leave it there."""
        self.request("move", id=tag, position=[float(v) for v in xyz_m])

    def tag_to_stop(self, tag: str, stop: int) -> None:
        """Carry the tag to stop ``stop`` of the site's tag path and leave it there."""
        self.request("tag", id=tag, stop=int(stop))

    def unplug(self, device_id: str, seconds: float | None = None) -> None:
        """Pull a device's cable (and plug it back after ``seconds``)."""
        self.request("unplug", id=device_id, seconds=seconds)

    def plug(self, device_id: str) -> None:
        self.request("plug", id=device_id)

    def truth(self) -> dict:
        """Every device property as simulated (for checks, never for the estimates)."""
        return self.request("truth")["site"]

    @property
    def stops(self) -> int:
        return len(self.site.tag_path)

    def nlos_pairs(self) -> set[frozenset]:
        """Links the site blocks; a hardware-delay pair needs a clear line of sight."""
        return {frozenset((n.a, n.b)) for n in self.site.nlos}
