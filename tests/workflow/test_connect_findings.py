"""Bad devices at the connect step, over the real serial stack: two devices flashed with the
same label, a device of another UWB configuration. One clear blocker each naming the devices
(and what to do), no device dropped from the list, and the step does not go on."""

from __future__ import annotations

from dataclasses import replace

import pytest

from app.core.site.flow import Flow, Session
from app.link import protocol as P
from app.link.sim import Simulator
from app.store import CalibrationStore
from app.workflow.bench import prepare
from app.workflow.station import identify
from app.workflow.steps import ConnectStep, StepContext
from tests.link.simhelp import grid_site


@pytest.fixture
def site_ports(tmp_path):
    site = grid_site(6)
    with Simulator(site, tmp_path / "ports", speed=2.0) as sim:
        yield site, sim.port_paths(), tmp_path


def _connect(tmp_path, idents):
    store = CalibrationStore(tmp_path / "db.sqlite")
    ctx = StepContext(session=Session(site="grid"), flow=Flow(), store=store, station=None)
    step = ConnectStep(ctx)
    step.start(0.0)
    step.identified(idents)
    ok = step.accept()
    store.close()
    return ok, step, ctx.session


def test_two_devices_with_the_same_label_are_both_listed_and_block(site_ports):
    site, ports, tmp = site_ports
    prepare(ports["A4"], "A3", P.Role.TALKER, site.uwb, identify_s=0)  # flashed wrongly
    ok, step, session = _connect(tmp, identify(list(ports.values())))
    assert not ok
    assert sorted(d.id for d in session.devices) == ["A1", "A2", "A3", "A3", "A5", "A6"]
    assert "device id A3 is used by more than one device" in step.failed
    assert "give every device its own id" in step.failed


def test_a_device_of_another_uwb_configuration_is_named(site_ports):
    site, ports, tmp = site_ports
    prepare(ports["A2"], "A2", P.Role.TALKER, replace(site.uwb, channel=2, prf_mhz=16), identify_s=0)
    ok, step, session = _connect(tmp, identify(list(ports.values())))
    assert not ok and len(session.devices) == 6
    assert "mixed UWB configurations" in step.failed
    assert "A2 (ch2-prf16" in step.failed and "ch5-prf64-p128-6800kbps" in step.failed
