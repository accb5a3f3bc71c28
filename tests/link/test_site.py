"""Site files: validation with clear messages, omitted properties drawn from the seed."""

from __future__ import annotations

import json

import pytest

from app.core.site.layout import CLOCK_PPM_SPREAD, HW_DELAY_SPREAD_NS, load_site, parse_site
from app.errors import InputError
from app.resources import DEMO_SITE


def _doc():
    return json.loads(DEMO_SITE.read_text())


def test_demo_site_parses_with_declared_values():
    site = load_site(DEMO_SITE)
    a1 = site.device("A1")
    assert a1.clock_ppm == 2.1 and a1.hw_delay_ns == 0.42 and a1.position_m == (0.3, 0.4, 2.6)
    assert site.extra_m("A3", "A1") == 0.8 and site.extra_m("A1", "A2") == 0.0
    assert len(site.usb_devices) == 10
    assert len({d.short_addr for d in site.devices}) == len(site.devices)


def test_omitted_properties_are_drawn_realistically_and_stably():
    site = load_site(DEMO_SITE)
    a5 = site.device("A5")
    assert abs(a5.clock_ppm) <= CLOCK_PPM_SPREAD and abs(a5.hw_delay_ns) <= HW_DELAY_SPREAD_NS
    assert len(a5.eui64) == 16 and int(a5.eui64, 16) >= 0 and a5.eui64 == a5.eui64.upper()
    ppms = [d.clock_ppm for d in site.devices if d.id in ("A5", "A6", "A7", "A8", "T1", "L1")]
    assert len(set(ppms)) == len(ppms)
    doc = _doc()
    doc["devices"].insert(0, {"id": "X9", "role": "anchor", "position": [1, 1, 1]})
    doc["devices"][5].pop("hw_delay_ns", None)
    other = parse_site(doc)
    assert other.device("A5") == a5  # adding a device does not shift another's draws
    doc["seed"] += 1
    assert parse_site(doc).device("A5").clock_ppm != a5.clock_ppm


@pytest.mark.parametrize("change,message", [
    (lambda d: d["devices"][0].update(role="boss"), "role"),
    (lambda d: d["devices"][1].update(id="A1"), "appears twice"),
    (lambda d: d["devices"][0].update(position=[1, 2]), "position"),
    (lambda d: d["devices"][0].update(clock_ppm="fast"), "clock_ppm"),
    (lambda d: d["nlos"].append({"from": "A1", "to": "Z9", "extra_m": 1}), "Z9"),
    (lambda d: d["uwb"].update(channel=6), "channel"),
    (lambda d: d["uwb"].update(prf_mhz=32), "prf_mhz"),
    (lambda d: d.update(devices=[]), "devices"),
    (lambda d: d.update(range_noise_m=-1), "range_noise_m"),
    (lambda d: d["devices"][0].update(id="A 1"), "not a device id"),
    (lambda d: d["devices"][0].update(id="X" * 17), "at most 16 characters"),
    (lambda d: d["devices"][0].update(board="Planche\u00e9"), "board"),
])
def test_bad_sites_are_input_errors_naming_the_key(change, message, tmp_path):
    doc = _doc()
    change(doc)
    path = tmp_path / "site.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(InputError, match=message) as exc:
        load_site(path)
    assert str(path) in str(exc.value)


def test_long_ids_are_fine():
    doc = _doc()
    doc["devices"][0]["id"] = "NORTH-WALL-AN-01"
    doc["nlos"][0]["from"] = "NORTH-WALL-AN-01"
    assert parse_site(doc).device("NORTH-WALL-AN-01").role == "anchor"


def test_broken_json_names_line_and_column(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text('{"name": "x",\n "devices": [}')
    with pytest.raises(InputError, match=r"line 2, column"):
        load_site(path)
