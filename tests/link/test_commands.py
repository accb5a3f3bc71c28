"""Commands over real pseudo-terminals: identity, configuration, memory, retries, discovery."""

from __future__ import annotations

import queue

import pytest

from app.core.site.layout import UwbConfig, load_site
from app.errors import InputError, LinkError
from app.link import protocol as P
from app.link.device import DeviceClient
from app.link.discovery import candidate_ports, read_ports_file, scan_ports, typed_port
from app.link.reader import PortReader, Received
from app.link.recorder import Recorder
from app.link.sim import SimControl, Simulator
from app.link.transport import SerialLink
from app.resources import DEMO_SITE
from tests.link.simhelp import grid_site, pump, record_for


@pytest.fixture
def sim(tmp_path):
    with Simulator(load_site(DEMO_SITE), tmp_path / "ports", control_path=tmp_path / "ctl.sock") as s:
        yield s


def _client(path, **kw):
    q: queue.Queue = queue.Queue(100_000)
    reader = PortReader(path, q, **kw).start()
    return reader, DeviceClient(reader), q


def test_device_state_commands_and_memory(sim):
    paths = sim.port_paths()
    reader, dev, q = _client(paths["A2"])
    try:
        info = dev.get_info()
        spec = sim.site.device("A2")
        assert (info.label, info.eui64, info.board, info.firmware) == (spec.id, spec.eui64, spec.board, spec.firmware)
        assert info.role == P.Role.TALKER and info.config.channel == 5 and info.ranging
        dev.set_antenna_delay(16500, 16400)
        assert dev.get_antenna_delay() == (16500, 16400)
        assert dev.read_calibration(5, 64) is None
        rec = P.CalibrationRecord(5, 64, -3.25, 0.5, -0.1021, 0.104, 75.85, -0.02, 16460, 1765000000)
        dev.write_calibration(rec)
        dev.stop_ranging()
        assert not dev.get_info().ranging
        dev.start_ranging()
        dev.set_role(P.Role.LISTENER)
        assert dev.get_info().role == P.Role.LISTENER
        dev.reboot()
        _wait_boot(q)
        got = dev.read_calibration(5, 64)
        assert got is not None and got.antenna_delay_ticks == 16460 and abs(got.clock_ppm + 3.25) < 1e-6
        after = dev.get_info()
        assert after.boot_count == info.boot_count + 1
        with pytest.raises(LinkError, match="refused"):
            dev.set_label("")
    finally:
        reader.stop()


def _wait_boot(q, timeout_s=10.0):
    import time

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            item = q.get(timeout=0.2)
        except queue.Empty:
            continue
        if isinstance(item, Received) and isinstance(item.message, P.Boot):
            return item.message
    raise AssertionError("no Boot event")


def test_label_set_on_one_device_names_it_in_others_reports(sim):
    paths = sim.port_paths()
    reader, dev, _ = _client(paths["A5"])
    dev.set_label("NORTH5")
    reader.stop()
    rec = Recorder([paths["A6"]], None)
    rec.open()
    pump(rec, lambda: any("NORTH5" in (r["initiator"], r["responder"]) for r in rec.kept), 15,
         "A6 to report an exchange with the renamed device")
    rec.close()


def test_configuration_mismatch_isolates_a_device(sim):
    paths = sim.port_paths()
    reader, dev, _ = _client(paths["A7"])
    dev.set_config(UwbConfig(channel=2, prf_mhz=64, preamble=128, data_rate_kbps=6800))
    reader.stop()
    rec = Recorder([paths["A8"]], None)
    rec.open()
    record_for(rec, 4.0)  # A8's neighbour table forgets A7 within its 3 s timeout
    rec.close()
    late = [r for r in rec.kept if r["time_s"] > 3.5]
    assert late and not any("A7" in (r["initiator"], r["responder"]) for r in late)
    with pytest.raises(ValueError, match="channel"):
        DeviceClient(reader).set_config(UwbConfig(channel=6))


class LosingLink(SerialLink):
    """A real serial link whose first ``lose`` writes never reach the device."""

    def __init__(self, name, lose):
        super().__init__(name)
        self.lose = lose

    def send(self, data):
        if self.lose:
            self.lose -= 1
            return
        super().send(data)


class LosingReplies(SerialLink):
    """A real serial link that throws away the first reply frame it reads (a lost ack)."""

    def __init__(self, name):
        super().__init__(name)
        self.armed = False
        self.done = False

    def send(self, data):
        if not self.done and data[2] == int(P.MsgType.REBOOT):
            self.armed, self.done = True, True
        super().send(data)

    def read(self, timeout):
        data = super().read(timeout)
        if self.armed and b"\xc0\x01\x40" in data:
            i = data.index(b"\xc0\x01\x40")
            data = data[:i + 3] + b"\x00" + data[i + 3:]  # corrupt the Ack: CRC fails
            self.armed = False
        return data


def test_lost_command_is_retried(sim):
    paths = sim.port_paths()
    reader, dev, _ = _client(paths["A3"], link_factory=lambda n: LosingLink(n, 2))
    try:
        assert dev.get_info().label == "A3"
        assert dev.retried == 2
    finally:
        reader.stop()


def test_retry_after_a_lost_ack_does_not_execute_twice(sim):
    paths = sim.port_paths()
    reader, dev, q = _client(paths["A4"], link_factory=LosingReplies)
    try:
        before = dev.get_info().boot_count
        dev.reboot()
        assert dev.retried >= 1  # the Ack was lost; a retry may also fall in the off-line time
        boots = []
        deadline = 50
        while deadline and len(boots) < 1:
            try:
                item = q.get(timeout=0.2)
            except queue.Empty:
                deadline -= 1
                continue
            if isinstance(item, Received) and isinstance(item.message, P.Boot):
                boots.append(item.message)
        assert [b.boot_count for b in boots] == [before + 1]
        record_for_queue = [q.get(timeout=5) for _ in range(20)]
        assert not any(isinstance(i, Received) and isinstance(i.message, P.Boot) for i in record_for_queue)
    finally:
        reader.stop()


def test_no_answer_is_a_link_error(tmp_path):
    reader, dev, _ = _client("loop://")
    dev.timeout_s, dev.retries = 0.05, 1
    try:
        with pytest.raises(LinkError, match="no answer to 'get info' after 2 attempts"):
            dev.get_info()
    finally:
        reader.stop()


def test_missing_port_is_a_link_error(tmp_path):
    with pytest.raises(LinkError, match="cannot open"):
        Recorder([str(tmp_path / "nope")], None).open()


def test_discovery(sim, tmp_path):
    class Port:
        def __init__(self, device, vid, pid):
            self.device, self.vid, self.pid, self.description = device, vid, pid, "x"

    found = scan_ports([Port("/dev/ttyACM0", 0x1366, 0x0105), Port("/dev/ttyACM1", 0x0483, 0x5740),
                        Port("/dev/ttyUSB0", 0x0403, 0x6001), Port("/dev/ttyS0", None, None)])
    assert [c.path for c in found] == ["/dev/ttyACM0", "/dev/ttyACM1"]
    assert "SEGGER" in found[0].reason and "STMicro" in found[1].reason
    pf = tmp_path / "ports.txt"
    pf.write_text("".join(f"{k} {v}\n" for k, v in sim.port_paths().items()) + "# comment\n")
    assert [c.device_id for c in read_ports_file(pf)][:2] == ["A1", "A2"]
    assert typed_port("socket://localhost:7000").reason == "URL"
    assert "not present" in typed_port(str(tmp_path / "missing")).reason
    with pytest.raises(InputError, match="empty port"):
        typed_port(" ")
    both = candidate_ports([sim.port_paths()["A1"]], pf, scan=False)
    assert len(both) == len(sim.port_paths())  # A1 once
    pf.write_text("lonely-word\n")
    with pytest.raises(InputError, match="line 1"):
        read_ports_file(pf)


def test_control_channel_socket(sim):
    ctl = SimControl(sim.control_path)
    assert set(ctl.ports()) == {d.id for d in sim.site.usb_devices}
    placed = ctl.place("A1", "A2", 5.0)
    assert placed["b"][0] == pytest.approx(placed["a"][0] + 5.0)
    assert ctl.laser("A1", "A2") == pytest.approx(5.0, abs=0.01)
    assert ctl.park_tag("T1", 2)["position"] == list(sim.site.tag_path[2])
    truth = ctl.truth()["site"]
    assert {d["id"] for d in truth["devices"]} == {d.id for d in sim.site.devices}
    with pytest.raises(InputError, match="no device"):
        ctl.unplug("ZZ")
    with pytest.raises(InputError, match="unknown command"):
        ctl.request("fly")


def test_twenty_devices_at_full_rate_short(tmp_path):
    """Short version of the benchmark: 20 USB devices, every port, zero loss."""
    site = grid_site(20)
    with Simulator(site, tmp_path / "ports") as sim:
        rec = Recorder(list(sim.port_paths().values()), None, sink=lambda row: None)
        rec.open()
        record_for(rec, 4.0)
        rec.close()
        stats = sim.call({"cmd": "stats"})
    assert rec.lost == 0
    assert all(s["dropped"]["total"] == 0 for s in stats["devices"].values())
    assert all(st.exchanges > 20 for st in rec.state.values())
    assert rec.exchanges > 2000


def test_every_command_of_a_new_client_is_executed_not_answered_from_the_reply_cache(tmp_path):
    """The device answers a retried token from its cache: a new client's (or a new program's)
    stop, start, stop must each be carried out, and a label set by one program must be what
    the next one reads (the simulator's truth)."""
    from app.core.site.layout import parse_site
    from app.link.sim import Simulator
    from app.workflow.bench import prepare
    from app.workflow.station import client, identify

    site = parse_site({"name": "two", "seed": 3, "uwb": {"channel": 5, "prf_mhz": 64,
                                                          "preamble": 128, "data_rate_kbps": 6800},
                       "devices": [{"id": "A1", "role": "anchor", "position": [0, 0, 2], "usb": True},
                                   {"id": "A2", "role": "anchor", "position": [5, 0, 2], "usb": True}]})
    with Simulator(site, tmp_path / "ports", speed=2.0) as sim:
        path = sim.port_paths()["A1"]
        rec = Recorder([path], None)
        rec.open(identify=False)
        try:
            for want in (False, True, False):
                c = client(rec.readers[0])  # a new client each time, as the steps do
                c.start_ranging() if want else c.stop_ranging()
                assert sim.call({"cmd": "truth"})["site"]["devices"][0]["ranging"] is want
        finally:
            rec.close()
        prepare(path, "B7", P.Role.TALKER, site.uwb, identify_s=0)
        assert [i.info.label for i in identify([path])] == ["B7"]  # at once, the next program
