"""Step 1: find the devices, ask who they are, check that they can work together."""

from __future__ import annotations

from PySide6.QtCore import Qt, QTimer
from PySide6.QtGui import QColor
from PySide6.QtWidgets import (QAbstractItemView, QHBoxLayout, QHeaderView, QLabel, QLineEdit,
                               QPushButton, QTableWidget, QTableWidgetItem)

from app.core.site.flow import PageId
from app.errors import InputError
from app.gui.widgets import FlowPage
from app.link.discovery import candidate_ports
from app.link.portwatch import PortWatcher

COLUMNS = ("id", "role", "EUI-64", "board", "firmware", "UWB configuration", "port", "link",
           "calibration database")


class ConnectPage(FlowPage):
    """Ports, device identities and the consistency checks of the flow."""

    page_id = PageId.CONNECT
    ok_text = "All devices answer and agree: press Next for the device calibration."

    def __init__(self, ctx, parent=None) -> None:
        super().__init__(ctx, parent)
        self.setSubTitle("Every device is asked for its identity, firmware and UWB configuration "
                         "over its own serial port.")
        row = QHBoxLayout()
        self.ports_label = QLabel("")
        self.ports_label.setWordWrap(True)
        row.addWidget(self.ports_label, 1)
        self.typed = QLineEdit()
        self.typed.setPlaceholderText("port path or URL, e.g. /dev/ttyACM0 or socket://host:port")
        self.connect_button = QPushButton("Connect")
        self.connect_button.clicked.connect(self.connect_devices)
        self.rescan_button = QPushButton("Rescan")
        self.rescan_button.clicked.connect(self._watch)
        if not ctx.simulated:
            row.addWidget(self.typed, 1)
            row.addWidget(self.rescan_button)
        row.addWidget(self.connect_button)
        # Hot-plug: new ports appear within a poll; a port that failed is tried again.
        self.watcher = PortWatcher()
        self._watch_timer = QTimer(self)
        self._watch_timer.setInterval(500)
        self._watch_timer.timeout.connect(self._watch)
        self.body.addLayout(row)
        self.table = QTableWidget(0, len(COLUMNS))
        self.table.setHorizontalHeaderLabels(COLUMNS)
        self.table.setEditTriggers(QAbstractItemView.EditTrigger.NoEditTriggers)
        self.table.verticalHeader().setVisible(False)
        header = self.table.horizontalHeader()
        header.setSectionResizeMode(QHeaderView.ResizeMode.ResizeToContents)
        # the port takes the room left (long simulator paths keep their tail: ".../uwb-A1")
        header.setSectionResizeMode(COLUMNS.index("port"), QHeaderView.ResizeMode.Stretch)
        self.table.setWordWrap(False)
        self.table.setTextElideMode(Qt.TextElideMode.ElideLeft)
        self.body.addWidget(self.table, 1)
        self.heard = QLabel("")
        self.heard.setWordWrap(True)
        self.body.addWidget(self.heard)
        self.errors: list[str] = []
        ctx.failed.connect(self._failed)
        ctx.simulator_ready.connect(self._simulator_ready)
        ctx.devices_changed.connect(self.tick)
        self._asked = False

    def initializePage(self) -> None:
        super().initializePage()
        if self.ctx.simulated:
            self.connect_button.setText("Reconnect")
            self.connect_button.setEnabled(False)
            if self.ctx.sim is None:
                self.ports_label.setText("Starting the simulated site ...")
                self.ctx.start_simulator()
        else:
            self._scan()
            self._watch_timer.start()

    def cleanupPage(self) -> None:
        self._watch_timer.stop()
        super().cleanupPage()

    def _watch(self) -> None:
        """One hot-plug poll: show new ports; connect new and retry failed ones once the
        technician has pressed Connect."""
        from app.workflow.hotplug import watch_step

        text, due = watch_step(self.watcher, self.ctx)
        self.candidates = self.watcher.paths
        self.ports_label.setText(text)
        if due and self._asked:
            self.ctx.connect_ports(due)

    def _scan(self) -> None:
        try:
            found = candidate_ports(scan=True)
        except InputError as exc:
            found = []
            self.errors.append(str(exc))
        self.candidates = [c.path for c in found]
        text = ", ".join(f"{c.path} ({c.reason})" for c in found) or "no UWB board found on USB"
        self.ports_label.setText(f"Ports: {text}")

    def _simulator_ready(self) -> None:
        ports = self.ctx.sim.ports
        n = len(ports)
        text = (f"Simulated site: {n} device{'s' if n != 1 else ''} on USB (pseudo-terminals: "
                f"{', '.join(ports)}).")
        radio = self.ctx.radio_only
        if radio:
            text += (f" {len(radio)} radio-only device{'s' if len(radio) != 1 else ''} went "
                     "through the bench one at a time and are heard through the gateway.")
        self.ports_label.setText(text)
        self._asked = True
        self.ctx.connect_ports(ports.values())

    def connect_devices(self) -> None:
        ports = list(getattr(self, "candidates", []))
        typed = self.typed.text().strip()
        if typed:
            try:
                ports = [c.path for c in candidate_ports([typed], scan=False)] + ports
            except InputError as exc:
                self._failed(str(exc))
                return
        if not ports:
            self._failed("no port to connect to: plug a device in, or type its port path")
            return
        self._asked = True
        self.ctx.connect_ports(ports)

    def _failed(self, message: str) -> None:
        if message not in self.errors:
            self.errors.append(message)
        self.tick()

    def refresh(self) -> None:
        devs = self.ctx.session.devices
        self.busy = bool(self.ctx.pending_ports) or (not devs and self._asked and not self.errors)
        if self.table.rowCount() != len(devs):
            self.table.setRowCount(len(devs))
        for r, d in enumerate(devs):
            known = ("hardware delay known" if d.known_delay else "new device") if d.ranges else \
                "listens only: nothing to calibrate"
            radio = d.port.startswith("bench:")
            link = "over the air" if radio else ("connected" if d.connected else "LOST")
            cells = (d.id, d.role, d.eui64, d.board, d.firmware, d.uwb_config, d.port, link, known)
            for c, text in enumerate(cells):
                item = self.table.item(r, c)
                if item is None:
                    item = QTableWidgetItem()
                    self.table.setItem(r, c, item)
                if item.text() != text:
                    item.setText(text)
                if c == 7:
                    item.setForeground(QColor("#1b5e20" if d.connected else "#b71c1c"))
        ex = self.ctx.collector.snapshot()
        usb = {d.id for d in devs}
        radio = sorted(i for i in ex.ids if i not in usb)
        self.heard.setText(("Heard over the air (not on USB): " + ", ".join(radio)) if radio else "")

    def validatePage(self) -> bool:
        """Next: the devices are taken (kept in the run's state for a resume)."""
        step = self.ctx.connect_step
        step.failed = ""
        step.accept()
        step.take_messages()  # the verdict panel showed them already
        return True

    def verdict_now(self):
        v = super().verdict_now()
        if self.errors and not self.ctx.session.devices:
            from app.core.site.flow import Verdict

            return Verdict(False, tuple(self.errors[-3:]), v.warnings)
        return v
