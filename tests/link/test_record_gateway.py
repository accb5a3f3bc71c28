"""``uwbc record --gateway ID``: one anchor on USB relays the radio-only anchors' ranges.

The site: ten anchors on the walls of a hall, only A1 on USB, no listener. Without the option
A1 reports its own exchanges only; with it, the Finals it overhears give the ranges of pairs
with no end on USB, within 0.25 m of distance + hardware delays + bias (the simulator's truth).
"""

from __future__ import annotations

import csv

import pytest

from app.link.sim import Simulator
from tests.helpers import call_uwbc, one_line_error
from tests.link.simhelp import installation_site
from tests.link.test_gateway import SPEED, _pair_errors


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("record_gw")
    site = installation_site(5, usb_anchors=("A1",), gateway=False)
    with Simulator(site, tmp / "ports", speed=SPEED) as s:
        pf = tmp / "ports.txt"
        pf.write_text("".join(f"{d} {p}\n" for d, p in s.port_paths().items()))
        yield {"site": site, "sim": s, "ports": pf, "tmp": tmp}


def _record(sim, name, *extra):
    out = sim["tmp"] / f"{name}.csv"
    rc, _, err = call_uwbc("record", "--ports-file", sim["ports"], "--seconds", "6", "-o", out,
                           "--db", sim["tmp"] / f"{name}.db", *extra)
    rows = []
    if out.exists():
        with out.open(newline="") as fh:
            rows = list(csv.DictReader(fh))
    return rc, err, rows


def _radio_pairs(rows):
    return {frozenset((r["initiator"], r["responder"])) for r in rows
            if r["over_air"] == "1" and "A1" not in (r["initiator"], r["responder"])}


def test_without_the_option_only_the_usb_anchors_own_exchanges_come(sim):
    rc, err, rows = _record(sim, "plain")
    assert rc == 0, err
    assert rows and not _radio_pairs(rows)


def test_an_anchor_in_gateway_mode_relays_the_radio_only_pairs(sim):
    rc, err, rows = _record(sim, "gw", "--gateway", "A1")
    assert rc == 0, err
    assert "A1 in gateway mode" in err
    pairs = _radio_pairs(rows)
    assert len(pairs) >= 15, sorted(map(sorted, pairs))
    truth = sim["sim"].call({"cmd": "truth"})["site"]
    anchors = {d.id for d in sim["site"].devices if d.role == "anchor"}
    errs = _pair_errors(rows, truth, anchors - {"A1"}, anchors - {"A1"})
    nlos = {frozenset((n.a, n.b)) for n in sim["site"].nlos}
    los = {p: e for p, e in errs.items() if frozenset(p) not in nlos}
    good = [p for p, e in los.items() if abs(e) < 0.25]
    assert los and len(good) >= 0.9 * len(los), los


def test_a_gateway_that_is_not_on_usb_is_a_one_line_error(sim):
    rc, err, _ = _record(sim, "bad", "--gateway", "A9")
    assert rc == 2 and one_line_error(err), err
    assert "--gateway A9" in err and "A1" in err
