"""Control requests of an installation: the bench, power, relayed-command conditions.

Mixed into :class:`app.link.sim.simulator.Simulator` (docs/simulator.md, control channel).
"""

from __future__ import annotations

from app.errors import InputError
from app.link.sim.ptyport import PtyPort


class InstallerCommands:
    """``bench``, ``power`` and ``relay`` control requests (the technician's hands)."""

    def _cmd_bench(self, r: dict) -> dict:
        """The technician plugs a device into the laptop at the bench (``plug`` true; a new
        port appears, for a radio-only device too) or pulls it out again (false)."""
        fw = self._fw(r)
        plug = r.get("plug", True)
        if not isinstance(plug, bool):
            raise InputError("plug: expected true or false")
        port = self.ports.get(fw.spec.id)
        if plug:
            if port is None:
                port = PtyPort(fw, self.port_dir / f"uwb-{fw.spec.id}")
                self.ports[fw.spec.id] = port
                fw.bench = True
            if port.state == PtyPort.UNPLUGGED:
                port.plug()
            return {"path": str(port.link_path), "state": port.state}
        if port is None:
            return {"state": PtyPort.UNPLUGGED}
        if fw.spec.usb:
            port.unplug(self.sim_time(), None)
            return {"state": port.state}
        # A radio-only device leaves the bench: its port is gone, it has no host any more.
        port.close()
        del self.ports[fw.spec.id]
        fw.bench = False
        fw.buffering = False
        fw.drops.no_host += len(fw.outbox)
        fw.outbox.clear()
        return {"state": PtyPort.UNPLUGGED}

    def _cmd_power(self, r: dict) -> dict:
        """Switch a device off (in its box, not yet mounted) or on (power-on boot)."""
        fw = self._fw(r)
        on = r.get("on")
        if not isinstance(on, bool):
            raise InputError("on: expected true or false")
        now = self.sim_time()
        if on and not fw.powered:
            fw.powered = True
            fw.boot(now, 0)
        elif not on and fw.powered:
            fw.powered = False
            fw.online = False
            fw.reboot_at = None
        return {"powered": fw.powered}

    def _cmd_relay(self, r: dict) -> dict:
        """Relayed commands: ``loss`` per direction (0 ... 1), ``latency_s`` one way, ``deaf``
        (ids of devices that never receive one); returns the counts so far."""
        relay = self.relay
        if "loss" in r:
            loss = r["loss"]
            if not isinstance(loss, (int, float)) or not 0 <= loss <= 1:
                raise InputError("loss: expected 0 ... 1")
            relay.loss = float(loss)
        if "latency_s" in r:
            lat = r["latency_s"]
            if not isinstance(lat, (int, float)) or not 0 <= lat <= 10:
                raise InputError("latency_s: expected 0 ... 10 s")
            relay.latency_s = float(lat)
        if "deaf" in r:
            relay.deaf = {self._fw({"id": d}).spec.id for d in r["deaf"]}
        return relay.stats()
