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

import logging
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from app.core.site import Site, load_site
from app.errors import InputError, LinkError
from app.link.discovery import read_ports_file
from app.link.sim.control import SimControl
from app.resources import ROOT, uwbc_command

log = logging.getLogger(__name__)

#: Seconds to wait for the simulator to announce its ports.
START_TIMEOUT_S = 30.0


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
        self.control: SimControl | None = None
        self.ports: dict[str, str] = {}

    def start(self) -> dict[str, str]:
        """Start the simulator; returns {device id: port path} of the USB devices."""
        self._dir = Path(tempfile.mkdtemp(prefix="uwbc-site-"))
        ports_file = self._dir / "ports.txt"
        sock = self._dir / "control.sock"
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(
            [str(ROOT)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p])}
        # the guard stops the simulator when this process ends, even by kill -9
        guard = [] if getattr(sys, "frozen", False) else [sys.executable, "-m", "app.workflow.simguard"]
        cmd = [*guard, *uwbc_command(), "simulate", str(self.site_path), "--port-dir",
               str(self._dir / "ports"), "--control", str(sock), "--ports-file", str(ports_file),
               "--speed", f"{self.speed:g}"]
        self._proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL,
                                      stderr=subprocess.PIPE, env=env, start_new_session=True)
        deadline = time.monotonic() + START_TIMEOUT_S
        while not (ports_file.exists() and sock.exists()):
            if self._proc.poll() is not None:
                err = (self._proc.stderr.read() or b"").decode(errors="replace").strip()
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
        if proc is not None:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(10)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(5)
            for pipe in (proc.stderr, proc.stdin):
                if pipe is not None:
                    pipe.close()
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
