"""The simulator: the AURA network, one pty per USB device, the control channel, one thread.

The loop wakes every ``tick_s`` (and whenever the control socket has a request), advances
the network to the current simulated time, and services every port: host commands in,
replies and events out. Simulated time runs ``speed`` times faster than the wall clock.
"""

from __future__ import annotations

import json
import logging
import math
import os
import queue
import random
import select
import socket
import threading
import time
from pathlib import Path

from app.core.ranging.constants import TICK_S
from app.core.files.ids import check_id
from app.core.site.layout import Site, site_to_json
from app.errors import InputError, ProtocolError
from app.link import protocol as P
from app.link.sim.aura import Network
from app.link.sim.ptyport import PtyPort
from app.link.sim.installer import InstallerCommands
from app.link.sim.relaying import RelayAir

log = logging.getLogger(__name__)

LASER_SIGMA_M = 0.0015


def vars_of(record) -> dict:
    """A calibration record as a dict (for ``truth``)."""
    return {k: getattr(record, k) for k in record.__dataclass_fields__}



def port_link_path(port_dir: Path, device_id: str) -> Path:
    """``port_dir/uwb-<ID>``: built only from a checked id, so it never leaves ``port_dir``."""
    return Path(port_dir) / f"uwb-{check_id(device_id, 'device id')}"


class Simulator(InstallerCommands):
    """A running simulated site.

    Parameters
    ----------
    site : the parsed site.
    port_dir : folder for the stable port symlinks (``uwb-<ID>``), like /dev/serial/by-id.
    speed : simulated seconds per wall-clock second.
    control_path : UNIX socket path for the control channel (None: no socket; use call()).
    tick_s : loop period [s, wall clock].
    buffer_events : events each device buffers while its port cannot take them (default
        firmware.BUFFER_EVENTS).
    """

    def __init__(self, site: Site, port_dir: str | Path, *, speed: float = 1.0,
                 control_path: str | Path | None = None, tick_s: float = 0.02,
                 buffer_events: int | None = None) -> None:
        if not (0.01 <= speed <= 100):
            raise InputError(f"simulation speed {speed} is outside 0.01 ... 100")
        self.site = site
        self.port_dir = Path(port_dir)
        self.speed = speed
        self.tick_s = tick_s
        self.control_path = Path(control_path) if control_path else None
        self.network = Network(site)
        if buffer_events is not None:
            for fw in self.network.devices:
                fw.buffer_limit = int(buffer_events)
        self.ports: dict[str, PtyPort] = {}
        self.rng = random.Random(site.seed ^ 0xC0FFEE)
        self.relay = RelayAir(self.network, random.Random(site.seed ^ 0xAE41A))
        self._requests: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        #: Set by :meth:`stop_from_signal`: a plain flag, no lock (see there).
        self._signalled = False
        self._thread: threading.Thread | None = None
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        self._server: socket.socket | None = None
        self._t0 = 0.0
        self.ready = threading.Event()

    # --- life cycle --------------------------------------------------------------------
    def open(self) -> dict[str, str]:
        """Create the ports and the control socket; returns {device id: port path}."""
        self.port_dir.mkdir(parents=True, exist_ok=True)
        for fw in self.network.devices:
            if fw.spec.usb:
                port = PtyPort(fw, port_link_path(self.port_dir, fw.spec.id))
                port.plug()
                self.ports[fw.spec.id] = port
        if self.control_path is not None:
            self.control_path.unlink(missing_ok=True)
            srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            srv.bind(str(self.control_path))
            srv.listen(8)
            srv.setblocking(False)
            self._server = srv
        self._t0 = time.monotonic()
        return self.port_paths()

    def port_paths(self) -> dict[str, str]:
        return {i: str(p.link_path) for i, p in self.ports.items()}

    def start(self) -> dict[str, str]:
        """open() and run the loop on a background thread."""
        paths = self.open()
        self._thread = threading.Thread(target=self._loop, name="simulator", daemon=True)
        self._thread.start()
        self.ready.wait(10)
        return paths

    def run(self, duration_s: float | None = None) -> None:
        """open() if needed and run the loop in this thread until stop() or the duration."""
        if not self.ports and self._server is None:
            self.open()
        if duration_s is not None:
            timer = threading.Timer(duration_s, self.stop)
            timer.daemon = True
            timer.start()
        self._loop()

    def stop(self) -> None:
        """Ask the loop to finish (from another thread; a signal handler calls
        :meth:`stop_from_signal`)."""
        self._stop.set()
        self._wake()

    def stop_from_signal(self) -> None:
        """Ask the loop to finish, from a signal handler: no lock is taken. ``Event.set``
        takes one, and a second signal arriving while the first handler holds it (SIGTERM from
        the owner and from the kernel when the owner dies) deadlocked the process."""
        self._signalled = True
        self._wake()

    def stopping(self) -> bool:
        """True once :meth:`stop` or :meth:`stop_from_signal` was called."""
        return self._signalled or self._stop.is_set()

    def _wake(self) -> None:
        try:
            os.write(self._wake_w, b"x")
        except OSError:
            pass

    def close(self) -> None:
        """Stop, join, remove ports and the socket."""
        self.stop()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(10)
        self._cleanup()

    def __enter__(self) -> "Simulator":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _cleanup(self) -> None:
        for port in self.ports.values():
            port.close()
        if self._server is not None:
            self._server.close()
            self._server = None
            if self.control_path is not None:
                self.control_path.unlink(missing_ok=True)
        for fd in (self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass
        self._wake_r = self._wake_w = -1

    # --- the loop ----------------------------------------------------------------------
    def sim_time(self) -> float:
        return (time.monotonic() - self._t0) * self.speed

    def _loop(self) -> None:
        self.ready.set()
        try:
            while not self.stopping():
                self._step()
                waits = [self._wake_r] + ([self._server] if self._server is not None else [])
                try:
                    ready, _, _ = select.select(waits, [], [], self.tick_s)
                except (OSError, ValueError):
                    break
                if self._wake_r in ready:
                    try:
                        os.read(self._wake_r, 4096)
                    except OSError:
                        pass
                if self._server is not None and self._server in ready:
                    self._accept()
                self._serve_calls()
        except Exception:  # noqa: BLE001 - log, then shut the ports down cleanly
            log.exception("simulator loop failed")
            raise
        finally:
            if self._thread is None:
                self._cleanup()

    def _step(self) -> None:
        now = self.sim_time()
        net = self.network
        net.reboot_due(now)
        net.advance(now, self.stopping)
        if self.stopping():
            return
        self.relay.service(now)
        for dev_id, port in self.ports.items():
            for msg_type, payload in port.service(now):
                fw = port.fw
                if not fw.online:
                    continue
                try:
                    msg = P.decode_message(msg_type, payload)
                except ProtocolError as exc:
                    log.debug("%s: bad command: %s", dev_id, exc)
                    continue
                if isinstance(msg, P.Relay):
                    self.relay.submit(port, fw, msg, now)
                    continue
                reply = fw.handle(msg, now)
                if reply is not None:
                    port.replies.append(reply.encode())
                    if isinstance(msg, (P.SetConfig, P.SetAntennaDelay)):
                        net.invalidate()

    # --- control channel ---------------------------------------------------------------
    def call(self, request: dict, timeout: float = 10.0) -> dict:
        """Run one control request on the loop thread; returns the reply dict."""
        if self._thread is None or not self._thread.is_alive():
            return self._handle(request)
        box: queue.Queue = queue.Queue(1)
        self._requests.put((request, box))
        try:
            os.write(self._wake_w, b"c")
        except OSError:
            pass
        return box.get(timeout=timeout)

    def _serve_calls(self) -> None:
        while True:
            try:
                request, box = self._requests.get_nowait()
            except queue.Empty:
                return
            box.put(self._handle(request))

    def _accept(self) -> None:
        try:
            conn, _ = self._server.accept()
        except (BlockingIOError, OSError):
            return
        with conn:
            conn.settimeout(2.0)
            buf = b""
            try:
                while not buf.endswith(b"\n") and len(buf) < 65536:
                    part = conn.recv(4096)
                    if not part:
                        break
                    buf += part
                try:
                    request = json.loads(buf.decode() or "null")
                except (UnicodeDecodeError, json.JSONDecodeError):
                    reply = {"ok": False, "error": "request is not one JSON object per line"}
                else:
                    reply = self._handle(request)
                conn.sendall((json.dumps(reply) + "\n").encode())
            except OSError as exc:
                log.debug("control connection failed: %s", exc)

    def _fw(self, request: dict, key: str = "id"):
        dev = request.get(key)
        fw = self.network.by_id.get(dev)
        if fw is None:
            raise InputError(f"no device {json.dumps(dev)} in the site")
        return fw

    def _port(self, request: dict) -> PtyPort:
        fw = self._fw(request)
        port = self.ports.get(fw.spec.id)
        if port is None:
            raise InputError(f"device {fw.spec.id} is not USB-connected")
        return port

    def _handle(self, request) -> dict:
        if not isinstance(request, dict) or not isinstance(request.get("cmd"), str):
            return {"ok": False, "error": "expected {\"cmd\": ...}"}
        handler = getattr(self, f"_cmd_{request['cmd']}", None)
        if handler is None:
            return {"ok": False, "error": f"unknown command {request['cmd']!r}"}
        # The network catches up first, so what the request changes (a device moved, a cable
        # pulled) takes effect now, not back at the loop's last step.
        self.network.advance(self.sim_time())
        try:
            return {"ok": True, **(handler(request) or {})}
        except (InputError, ValueError, TypeError, KeyError) as exc:
            return {"ok": False, "error": str(exc)}

    def _cmd_ping(self, r: dict) -> dict:
        return {"sim_time_s": self.sim_time()}

    def _cmd_ports(self, r: dict) -> dict:
        return {"ports": self.port_paths()}

    def _cmd_truth(self, r: dict) -> dict:
        net = self.network
        doc = site_to_json(self.site)
        now = self.sim_time()
        for d, fw in zip(doc["devices"], net.devices):
            d["position_now"] = list(net.position(fw.index, now))
            d["short_addr"] = fw.short_addr
            d["label"] = fw.label
            d["antenna_delay"] = list(fw.antenna_delay)
            d["monitor"] = int(fw.monitor)
            d["stored_position_mm"] = list(fw.position_mm) if fw.position_mm else None
            d["stored_calibration"] = [vars_of(c) for c in fw.calibration.values()]
            d["identify_count"] = fw.identify_count
            d["identifying"] = fw.identifying(now)
            d["ranging"] = bool(fw.ranging)
        doc["bias"] = {k: getattr(net.radio.bias, k) for k in ("a1", "a2", "a3", "a4")}
        doc["speed_of_light_m_s"] = 299_702_547.0
        return {"site": doc}

    def _cmd_stats(self, r: dict) -> dict:
        out = {}
        for fw in self.network.devices:
            port = self.ports.get(fw.spec.id)
            out[fw.spec.id] = {
                "generated": fw.generated, "seq": fw.seq, "boot_count": fw.boot_count,
                "exchanges": fw.exchanges, "buffered": len(fw.outbox), "online": fw.online,
                "dropped": fw.drops.as_dict(), "dropped_seqs": fw.drops.seqs() if r.get("seqs") else None,
                "port": None if port is None else {"state": port.state, "host_open": port.host_open,
                                                   "ready": port.ready, "unplugs": port.unplugs,
                                                   "written_bytes": port.written},
            }
        s = self.network.stats
        return {"devices": out, "network": {"slots": s.slots, "deferrals": s.deferrals,
                                            "exchanges": s.exchanges, "packets_lost": s.packets_lost},
                "sim_time_s": self.sim_time()}

    def _set_position(self, fw, pos) -> None:
        if not isinstance(pos, (list, tuple)) or len(pos) != 3 or not all(
                isinstance(v, (int, float)) and math.isfinite(v) for v in pos):
            raise InputError("position: expected [x, y, z] in metres")
        net = self.network
        net.positions[fw.index] = [float(v) for v in pos]
        net.moving[fw.index] = False
        net.parked.pop(fw.index, None)
        net.invalidate()

    def _cmd_move(self, r: dict) -> dict:
        fw = self._fw(r)
        self._set_position(fw, r.get("position"))
        return {"position": self.network.positions[fw.index]}

    def _cmd_place(self, r: dict) -> dict:
        a, b = self._fw(r, "a"), self._fw(r, "b")
        d = r.get("distance_m")
        if not isinstance(d, (int, float)) or not (0.1 <= d <= 200):
            raise InputError("distance_m: expected 0.1 ... 200 m")
        pa = self.network.position(a.index, self.sim_time())
        self._set_position(b, [pa[0] + float(d), pa[1], pa[2]])
        # b now stands away from its installed place, so the pair has a clear line of sight
        # (Network.displaced); a `move` back restores the site's NLOS links.
        self.network.invalidate()
        return {"a": list(pa), "b": self.network.positions[b.index]}

    def _cmd_laser(self, r: dict) -> dict:
        a, b = self._fw(r, "a"), self._fw(r, "b")
        now = self.sim_time()
        pa, pb = self.network.position(a.index, now), self.network.position(b.index, now)
        true = math.dist(pa, pb)
        return {"distance_m": round(true + self.rng.gauss(0.0, LASER_SIGMA_M), 3)}

    def _cmd_tag(self, r: dict) -> dict:
        fw = self._fw(r)
        net = self.network
        if r.get("walk"):
            net.parked.pop(fw.index, None)
            net.moving[fw.index] = fw.spec.role == "tag" and bool(self.site.tag_path)
        else:
            stop = r.get("stop")
            if not isinstance(stop, int) or not (0 <= stop < len(self.site.tag_path)):
                raise InputError(f"stop: expected 0 ... {len(self.site.tag_path) - 1}")
            net.parked[fw.index] = tuple(self.site.tag_path[stop])
        net.invalidate()
        return {"position": list(net.position(fw.index, self.sim_time()))}

    def _cmd_garbage(self, r: dict) -> dict:
        port = self._port(r)
        n = int(r.get("n", 64))
        if not 1 <= n <= 65536:
            raise InputError("n: expected 1 ... 65536 bytes")
        data = bytes(self.rng.getrandbits(8) for _ in range(n))
        port.inject_garbage(data, inside_frame=bool(r.get("inside", False)))
        return {"bytes": n}

    def _cmd_drop_byte(self, r: dict) -> dict:
        port = self._port(r)
        port.drop_byte(int(r.get("count", 1)))
        return {}

    def _cmd_unplug(self, r: dict) -> dict:
        port = self._port(r)
        seconds = r.get("seconds")
        if seconds is not None and (not isinstance(seconds, (int, float)) or not 0 < seconds <= 3600):
            raise InputError("seconds: expected 0 ... 3600 (or null to stay unplugged)")
        port.unplug(self.sim_time(), seconds)
        return {"state": port.state}

    def _cmd_plug(self, r: dict) -> dict:
        port = self._port(r)
        if port.state == PtyPort.UNPLUGGED:
            port.plug()
        return {"state": port.state, "path": str(port.link_path)}

    def _cmd_reboot(self, r: dict) -> dict:
        fw = self._fw(r)
        self.network.power_cycle(fw, self.sim_time())
        return {}

    def _cmd_clock_jump(self, r: dict) -> dict:
        fw = self._fw(r)
        ticks = r.get("ticks")
        if not isinstance(ticks, int):
            raise InputError("ticks: expected an integer number of device ticks")
        self.network.clocks[fw.index].jump(ticks)
        return {"jump_s": ticks * TICK_S}
