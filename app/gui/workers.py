"""Serial I/O off the GUI thread: one LinkWorker per port, each in its own QThread.

A worker opens its port, asks the device who it is, then (for anchors and tags) records:
every batch goes into the session journal (its own database connection) and its exchanges
to the GUI thread as an immutable :class:`ExchangeBatch`. A pulled cable is reported as
``link_lost`` and ``link_restored``; the recorder re-opens the port by itself. Commands to
the device (ranging on/off, the calibration record) arrive as queued signals. The
:class:`LinkHub` owns the workers and their threads and stops them.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from types import MappingProxyType

from PySide6.QtCore import QObject, Qt, QThread, QTimer, Signal, Slot

from app.errors import UwbcError
from app.link.recorder import Recorder
from app.workflow.station import Identity, client

log = logging.getLogger(__name__)

#: The worker drains its port this often [ms] ...
PUMP_MS = 50
#: ... for at most this long each time [s], so queued commands and stop get their turn.
PUMP_BUDGET_S = 0.04


@dataclass(frozen=True)
class ExchangeBatch:
    """Exchange rows of one port (read-only mappings) and the recorder's start time."""

    device: str
    t0: float
    rows: tuple


class _Requests(QObject):
    """Signals from the GUI thread to one worker (queued into the worker's thread)."""

    ranging = Signal(bool)
    calibration = Signal(object)
    monitor = Signal()
    over_air = Signal(object)  # [app.workflow.ota.Target]
    stop = Signal()


class LinkWorker(QObject):
    """Records one port (see module docstring); lives in its own QThread."""

    identified = Signal(object)        # Identity
    exchanges_received = Signal(object)  # ExchangeBatch
    link_lost = Signal(str)            # device id
    link_restored = Signal(str)
    failed = Signal(str, str)          # port, message
    command_finished = Signal(str, str, bool, str)  # device, command, ok, message
    over_air_finished = Signal(str, object)  # gateway, [app.workflow.ota.DeviceWrite]
    stopped = Signal(str)              # port

    def __init__(self, port: str, store, session_id: int | None,
                 record_roles=("anchor", "tag"), device_rate: float = 1.0) -> None:
        super().__init__()
        self.device_rate = device_rate  # device seconds per host second (a simulation's speed)
        self.port = port
        self.store = store
        self.session_id = session_id
        self.record_roles = tuple(record_roles)
        self.device = ""
        self._rec: Recorder | None = None
        self._journal = None
        self._rows: list[dict] = []
        self._timer: QTimer | None = None
        self._connected = True
        self._closed = False

    @Slot()
    def start(self) -> None:
        rec = Recorder([self.port], None, sink=self._rows.append, window_s=0.0,
                       device_rate=self.device_rate)
        try:
            rec.open(identify=False)
            info = client(rec.readers[0]).get_info()
        except UwbcError as exc:
            rec.close()
            self.failed.emit(self.port, str(exc))
            self._finish()
            return
        ident = Identity(self.port, info)
        self.device = ident.id
        rec.state[self.port].info = info
        self.identified.emit(ident)
        if ident.role not in self.record_roles:
            rec.close()  # a listener: identified, nothing to record for the commissioning
            self._finish()
            return
        if self.store is not None and self.session_id is not None:
            self._journal = self.store.journal(self.session_id)
            rec.journal = self._journal
        self._rec = rec
        self._timer = QTimer(self)
        self._timer.setInterval(PUMP_MS)
        self._timer.timeout.connect(self._pump)
        self._timer.start()

    def _pump(self) -> None:
        rec = self._rec
        if rec is None:
            return
        end = time.monotonic() + PUMP_BUDGET_S
        while rec.poll(0.0) and time.monotonic() < end:
            pass
        if self._rows:
            rows, self._rows[:] = tuple(MappingProxyType(r) for r in self._rows), []
            self.exchanges_received.emit(ExchangeBatch(self.device, rec.t0, rows))
        up = rec.state[self.port].connected
        if up != self._connected:
            self._connected = up
            (self.link_restored if up else self.link_lost).emit(self.device)

    def _client(self):
        if self._rec is None:
            raise UwbcError(f"{self.port}: not recording")
        return client(self._rec.readers[0])

    @Slot(bool)
    def set_ranging(self, on: bool) -> None:
        what = "start ranging" if on else "stop ranging"
        try:
            c = self._client()
            if on:
                c.start_ranging()
            else:
                c.stop_ranging()
            self.command_finished.emit(self.device, what, True, "")
        except UwbcError as exc:
            self.command_finished.emit(self.device, what, False, str(exc))

    @Slot(object)
    def write_calibration(self, record) -> None:
        try:
            self._client().write_calibration(record)
            self.command_finished.emit(self.device, "write calibration", True, "")
        except UwbcError as exc:
            self.command_finished.emit(self.device, "write calibration", False, str(exc))

    @Slot()
    def set_monitor(self) -> None:
        """Gateway mode: the device reports every Final it overhears (the radio-only ranges)."""
        from app.link import protocol as P

        try:
            self._client().set_monitor(P.Monitor.FINALS)
            self.command_finished.emit(self.device, "gateway mode", True, "")
        except UwbcError as exc:
            self.command_finished.emit(self.device, "gateway mode", False, str(exc))

    @Slot(object)
    def write_over_air(self, targets) -> None:
        """Positions and calibrations through this gateway into radio-only devices, read back.

        Runs on this worker's thread: the relayed replies come on this port, and recording
        carries on when it is done."""
        from app.workflow.ota import DeviceWrite, write_devices

        try:
            results = write_devices(self._rec.readers[0] if self._rec else None, targets,
                                    gateway=self.device)
        except (UwbcError, AttributeError) as exc:
            results = [DeviceWrite(t.id, False, f"{self.device}: {exc}", 0, 0) for t in targets]
        self.over_air_finished.emit(self.device, results)

    @Slot()
    def stop(self) -> None:
        if self._timer is not None:
            self._timer.stop()
        rec, self._rec = self._rec, None
        if rec is not None:
            rec.close()
            if self._rows:
                rows, self._rows[:] = tuple(MappingProxyType(r) for r in self._rows), []
                self.exchanges_received.emit(ExchangeBatch(self.device, rec.t0, rows))
        if self._journal is not None:
            self._journal.close()
            self._journal = None
        self._finish()

    def _finish(self) -> None:
        if not self._closed:
            self._closed = True
            self.stopped.emit(self.port)


class LinkHub(QObject):
    """The LinkWorkers of every port, their threads, and the requests to them."""

    identified = Signal(object)
    exchanges_received = Signal(object)
    link_lost = Signal(str)
    link_restored = Signal(str)
    failed = Signal(str, str)
    command_finished = Signal(str, str, bool, str)
    over_air_finished = Signal(str, object)

    def __init__(self, parent=None) -> None:
        super().__init__(parent)
        self._threads: dict[str, QThread] = {}
        self._workers: dict[str, LinkWorker] = {}
        self._requests: dict[str, _Requests] = {}
        self._by_device: dict[str, str] = {}
        #: Device seconds per host second: the simulation's speed (1 for real devices).
        self.device_rate = 1.0
        #: Roles whose ports are recorded (a gateway site records its listener too).
        self.record_roles = ("anchor", "tag")

    def open(self, ports, store, session_id) -> None:
        """Start a worker for every port (identification first, then recording)."""
        for port in ports:
            if port in self._threads:
                continue
            thread = QThread(self)
            thread.setObjectName(f"link {port}")
            worker = LinkWorker(port, store, session_id, record_roles=self.record_roles,
                                device_rate=self.device_rate)
            worker.moveToThread(thread)
            req = _Requests()
            req.ranging.connect(worker.set_ranging)
            req.calibration.connect(worker.write_calibration)
            req.monitor.connect(worker.set_monitor)
            req.over_air.connect(worker.write_over_air)
            worker.over_air_finished.connect(self.over_air_finished)
            req.stop.connect(worker.stop)
            thread.started.connect(worker.start)
            # quit from the worker's own thread: the GUI thread may be waiting for it
            worker.stopped.connect(thread.quit, Qt.ConnectionType.DirectConnection)
            worker.identified.connect(self._on_identified)
            worker.exchanges_received.connect(self.exchanges_received)
            worker.link_lost.connect(self.link_lost)
            worker.link_restored.connect(self.link_restored)
            worker.failed.connect(self.failed)
            worker.command_finished.connect(self.command_finished)
            self._threads[port], self._workers[port], self._requests[port] = thread, worker, req
            thread.start()

    def _on_identified(self, ident: Identity) -> None:
        self._by_device[ident.id] = ident.port
        self.identified.emit(ident)

    def recording(self) -> list[str]:
        """Devices whose worker is recording."""
        return [d for d, p in self._by_device.items() if self._threads[p].isRunning()
                and self._workers[p]._rec is not None]

    def set_ranging(self, device: str, on: bool) -> None:
        self._requests[self._by_device[device]].ranging.emit(bool(on))

    def write_calibration(self, device: str, record) -> None:
        self._requests[self._by_device[device]].calibration.emit(record)

    def on_port(self, device: str) -> bool:
        """The device has a link worker (it is on a USB port of this laptop)."""
        return device in self._by_device

    def set_monitor(self, device: str) -> None:
        self._requests[self._by_device[device]].monitor.emit()

    def write_over_air(self, gateway: str, targets) -> None:
        self._requests[self._by_device[gateway]].over_air.emit(list(targets))

    def threads(self) -> list[QThread]:
        return list(self._threads.values())

    def shutdown(self, timeout_ms: int = 15000) -> None:
        """Stop every worker (the journal gets what was received) and wait for the threads."""
        for port, thread in self._threads.items():
            if thread.isRunning():
                self._requests[port].stop.emit()
        deadline = time.monotonic() + timeout_ms / 1000
        for port, thread in self._threads.items():
            left = max(1, int((deadline - time.monotonic()) * 1000))
            if not thread.wait(left):
                log.warning("%s: link worker did not stop in time", port)
                thread.quit()
                thread.wait(2000)
        self._threads.clear()
        self._workers.clear()
        self._requests.clear()
