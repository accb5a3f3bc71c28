"""``uwbc simulate SITE``: the simulated devices of a site on pseudo-terminals."""

from __future__ import annotations

import argparse
import logging
import os
import shutil
import signal
import sys
import tempfile
import threading
from pathlib import Path

from app.core.files.outputs import write_text
from app.core.site.layout import load_site

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "simulate", help="run a simulated site's devices on pseudo-terminals",
        description="Run the simulated AURA network of SITE. Every USB-connected device appears "
        "as a pseudo-terminal behind a stable path; prints 'ID PATH' per device and runs until "
        "interrupted (Ctrl-C or SIGTERM: clean exit 0). See docs/simulator.md.")
    p.add_argument("site", metavar="SITE", help="site JSON file")
    p.add_argument("--ports-file", metavar="FILE", help="also write the 'ID PATH' lines to FILE")
    p.add_argument("--port-dir", metavar="DIR",
                   help="folder for the port paths (default: a new temporary folder, removed at exit)")
    p.add_argument("--control", metavar="PATH",
                   help="UNIX socket of the control channel (default: PORT_DIR/control.sock)")
    p.add_argument("--speed", type=float, default=1.0,
                   help="simulated seconds per real second (default 1)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S real seconds")
    # Set by the process that owns this simulator (app.workflow.simsite): stop when the pipe
    # closes, i.e. when the owner ends in any way, and then remove the owner's folder.
    p.add_argument("--parent-pipe", type=int, metavar="FD", help=argparse.SUPPRESS)
    p.add_argument("--owned-dir", metavar="DIR", help=argparse.SUPPRESS)
    p.set_defaults(func=run)


def _watch_parent(fd: int, sim, orphaned: threading.Event) -> None:
    """Stop ``sim`` when the pipe ``fd`` reaches end-of-file (its owner has ended)."""

    def watch() -> None:
        while True:
            try:
                if not os.read(fd, 64):
                    break
            except InterruptedError:
                continue
            except OSError:
                break
        log.info("the owning process has ended: stopping the simulator")
        orphaned.set()
        sim.stop()

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def run(args: argparse.Namespace) -> int:
    from app.errors import InputError
    from app.link.sim import Simulator

    site = load_site(args.site)
    if args.duration is not None and args.duration <= 0:
        raise InputError(f"--duration {args.duration}: expected a positive number of seconds")
    own_dir = args.port_dir is None
    port_dir = Path(tempfile.mkdtemp(prefix="uwbc-sim-")) if own_dir else Path(args.port_dir)
    control = Path(args.control) if args.control else port_dir / "control.sock"
    sim = Simulator(site, port_dir, speed=args.speed, control_path=control)
    previous = {s: signal.signal(s, lambda *_: sim.stop_from_signal())
                for s in (signal.SIGINT, signal.SIGTERM)}
    orphaned = threading.Event()
    parent_pid = os.getppid()
    if args.parent_pipe is not None:
        _watch_parent(args.parent_pipe, sim, orphaned)
    try:
        ports = sim.open()
        lines = [f"{dev} {path}" for dev, path in ports.items()]
        if args.ports_file:
            write_text(args.ports_file, "".join(line + "\n" for line in lines),
                       inputs=[args.site], what="ports file")
        for line in lines:
            print(line)
        sys.stdout.flush()
        print(f"uwbc simulate: {site.name}: {len(site.devices)} devices, {len(ports)} on USB; "
              f"control channel {control}", file=sys.stderr, flush=True)
        sim.run(args.duration)
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        sim.close()
        if own_dir:
            shutil.rmtree(port_dir, ignore_errors=True)
        if args.owned_dir and (orphaned.is_set() or os.getppid() != parent_pid):
            shutil.rmtree(args.owned_dir, ignore_errors=True)  # the owner cannot any more
    return 0
