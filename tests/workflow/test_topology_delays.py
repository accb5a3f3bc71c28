"""Device offsets of ``uwbc solve --device-offsets`` stored as "topology" hardware delays:
against the synthetic truth (a hall whose anchors add known offsets to their ranges), the
database round trip (value, std, method), and the rank rule (a measured delay stays in force).
"""

from dataclasses import replace

import numpy as np
import pytest

from app.core.topology import offsets as device_offsets
from app.core.ranging.constants import SPEED_OF_LIGHT_AIR_M_S
from app.core.topology.pipeline import SolveOptions, solve_topology
from app.store import CalibrationStore
from app.workflow.topology_delays import store_offsets
from tests.fixtures import scenarios
from tests.helpers import call_uwbc, one_line_error

CFG = "ch5-prf64-p128-6800kbps"


def _eui(k: int) -> str:
    return f"00000000C0FFEE{k:02X}"


def _hall_with_offsets(seed: int):
    sc = scenarios.hall(seed)
    rd = sc.ranges
    anchors = [d for d, t in zip(rd.device_ids, rd.is_tag) if not t]
    rng = np.random.default_rng(seed)
    truth = {a: float(v) for a, v in zip(anchors, rng.uniform(-0.15, 0.15, len(anchors)))}
    per = np.array([truth.get(device_offsets.device_of(d), 0.0) for d in rd.device_ids])
    data = replace(rd, range_m=rd.range_m + per[rd.from_index] + per[rd.to_index])
    return sc, data, anchors, truth


@pytest.fixture(scope="module")
def solved():
    sc, data, anchors, truth = _hall_with_offsets(1)
    res = solve_topology(data, sc.survey, SolveOptions(sigma_ga_m=sc.sigma_ga_m,
                                                      device_offsets=True))
    return sc, data, anchors, truth, res


def _store(tmp_path, anchors, name="cal.db"):
    store = CalibrationStore(tmp_path / name)
    for k, a in enumerate(anchors):
        store.upsert_device(_eui(k), short_id=a, role="anchor", uwb_config=CFG)
    return store


def test_the_delay_of_an_offset_follows_the_interfaces_convention():
    """A delay X lengthens a range between a and b by c (X_a + X_b) / 2 (INTERFACES, site
    JSON hw_delay_ns; paper eq. 11): two devices of offsets o_a, o_b give that growth."""
    o_a, o_b = 0.12, -0.05
    x_a, x_b = (device_offsets.offset_to_delay_ns(o) for o in (o_a, o_b))
    growth = SPEED_OF_LIGHT_AIR_M_S * (x_a + x_b) * 1e-9 / 2
    assert growth == pytest.approx(o_a + o_b, abs=1e-12)
    assert x_a > 0 > x_b                      # a longer range is a positive delay


def test_stored_delays_match_the_true_offsets_within_their_std(solved, tmp_path):
    sc, data, anchors, truth, res = solved
    store = _store(tmp_path, anchors)
    lines = store_offsets(store, res.device_offsets)
    by = {line.device_id: line for line in lines}
    for k, a in enumerate(anchors):
        assert by[a].status == "in force", by[a].text
        cal = store.current_calibration(_eui(k), CFG).hw_delay
        assert cal.method == "topology"
        true_ns = 2 * truth[a] / SPEED_OF_LIGHT_AIR_M_S * 1e9
        assert abs(cal.delay_ns - true_ns) <= max(3 * cal.std_ns, 0.15), (a, cal, true_ns)
        assert 0 < cal.std_ns < 0.5
    # the tags are not in this database: named, nothing stored for them
    tags = {device_offsets.device_of(d) for d, t in zip(data.device_ids, data.is_tag) if t}
    for t in tags:
        if t in by:
            assert by[t].status == "not stored" and "no device" in by[t].text
    store.close()


def test_the_database_round_trip_keeps_value_std_and_method(solved, tmp_path):
    sc, data, anchors, truth, res = solved
    store = _store(tmp_path, anchors)
    store_offsets(store, res.device_offsets)
    est = {e.device_id: e for e in device_offsets.delay_estimates(res.device_offsets)}
    store.close()
    again = CalibrationStore(tmp_path / "cal.db")        # read back from the file
    for k, a in enumerate(anchors):
        rec = again.current_calibration(_eui(k), CFG).hw_delay
        assert rec.method == "topology"
        assert rec.delay_ns == pytest.approx(est[a].delay_ns, rel=1e-12)
        assert rec.std_ns == pytest.approx(est[a].std_ns, rel=1e-12)
    again.close()


def test_a_measured_delay_stays_in_force_over_a_newer_topology_estimate(solved, tmp_path):
    sc, data, anchors, truth, res = solved
    store = _store(tmp_path, anchors)
    measured = store.record_hw_delay(_eui(0), CFG, 0.321, 0.01, method="hw-delay",
                                     measured_at=1_000_000_000.0)        # years older
    lines = {line.device_id: line for line in store_offsets(store, res.device_offsets)}
    assert lines[anchors[0]].status == "history"
    assert "newer record of lower rank" in lines[anchors[0]].text
    assert "+0.321" in lines[anchors[0]].text and "hw-delay" in lines[anchors[0]].text
    cur = store.current_calibration(_eui(0), CFG).hw_delay
    assert cur.uid == measured.uid
    history = store.hw_delay_history(_eui(0), CFG)
    assert [h.method for h in history] == ["topology", "hw-delay"]     # kept, newest first
    # the other anchors had nothing in force: their estimates are
    assert lines[anchors[1]].status == "in force"
    # a later measurement displaces a topology estimate as usual
    store.record_hw_delay(_eui(1), CFG, 0.5, 0.02, method="hw-delay")
    assert store.current_calibration(_eui(1), CFG).hw_delay.method == "hw-delay"
    # and a newer topology estimate replaces an older one
    store_offsets(store, res.device_offsets)
    cur2 = store.current_calibration(_eui(2), CFG).hw_delay
    assert cur2.method == "topology" and len(store.hw_delay_history(_eui(2), CFG)) == 2
    store.close()


def test_an_import_keeps_the_measured_delay_in_force_whichever_side_has_it(solved, tmp_path):
    sc, data, anchors, truth, res = solved
    topo = _store(tmp_path, anchors, "topo.db")
    store_offsets(topo, res.device_offsets, measured_at=2_000_000_000.0)  # newer, small std
    topo.export_calibrations(tmp_path / "topo.json")
    meas = _store(tmp_path, anchors, "meas.db")
    meas.record_hw_delay(_eui(0), CFG, 0.321, 0.5, method="hw-delay",
                         measured_at=1_000_000_000.0)                     # older, larger std
    meas.export_calibrations(tmp_path / "meas.json")
    meas.import_calibrations(tmp_path / "topo.json")
    assert meas.current_calibration(_eui(0), CFG).hw_delay.method == "hw-delay"
    topo.import_calibrations(tmp_path / "meas.json")
    assert topo.current_calibration(_eui(0), CFG).hw_delay.method == "hw-delay"
    topo.close()
    meas.close()


def test_unidentifiable_offsets_are_not_stored(tmp_path):
    sc = scenarios.hall(3)
    rd = sc.ranges
    idx = np.flatnonzero(rd.is_tag[rd.from_index] != rd.is_tag[rd.to_index])
    data = replace(rd, from_index=rd.from_index[idx], to_index=rd.to_index[idx],
                   range_m=rd.range_m[idx] + 0.2, std_m=rd.std_m[idx], rssi_dbm=rd.rssi_dbm[idx],
                   lines=None if rd.lines is None else rd.lines[idx])
    res = solve_topology(data, sc.survey, SolveOptions(sigma_ga_m=sc.sigma_ga_m,
                                                      device_offsets=True))
    anchors = [d for d, t in zip(rd.device_ids, rd.is_tag) if not t]
    store = _store(tmp_path, anchors)
    lines = store_offsets(store, res.device_offsets)
    assert lines and all(line.status == "not stored" for line in lines)
    assert all(store.current_calibration(_eui(k), CFG).hw_delay is None
               for k in range(len(anchors)))
    store.close()


def _write_csvs(tmp_path, sc, data):
    rp, sp = tmp_path / "ranges.csv", tmp_path / "survey.csv"
    rp.write_text("from,to,range_m\n" + "".join(
        f"{data.device_ids[a]},{data.device_ids[b]},{r:.5f}\n"
        for a, b, r in zip(data.from_index, data.to_index, data.range_m)))
    sp.write_text("id,x,y,z\n" + "".join(
        f"{d},{p[0]:.4f},{p[1]:.4f},{p[2]:.4f}\n" for d, p in zip(sc.survey.ids, sc.survey.xyz_m)))
    return rp, sp


def test_uwbc_solve_store_offsets_writes_the_database(solved, tmp_path):
    sc, data, anchors, truth, res = solved
    rp, sp = _write_csvs(tmp_path, sc, data)
    _store(tmp_path, anchors).close()
    rc, out, err = call_uwbc("solve", rp, "--survey", sp, "--device-offsets", "--store-offsets",
                             "--db", tmp_path / "cal.db", "-o", tmp_path / "res.json")
    assert rc in (0, 1), err                   # 1: an acceptance note, the result is written
    assert f"{len(anchors)} of " in out and "stored in" in out
    store = CalibrationStore(tmp_path / "cal.db")
    for k, a in enumerate(anchors):
        rec = store.current_calibration(_eui(k), CFG).hw_delay
        true_ns = 2 * truth[a] / SPEED_OF_LIGHT_AIR_M_S * 1e9
        assert rec.method == "topology" and abs(rec.delay_ns - true_ns) <= max(3 * rec.std_ns, 0.15)
    store.close()


@pytest.mark.parametrize("args, msg", [(["--store-offsets"], "--device-offsets"),
                                       (["--db", "x.db"], "--store-offsets")])
def test_store_options_without_their_partner_are_one_line_errors(tmp_path, args, msg):
    sc = scenarios.hall(1)
    rp, sp = _write_csvs(tmp_path, sc, sc.ranges)
    rc, out, err = call_uwbc("solve", rp, "--survey", sp, *args, "-o", tmp_path / "res.json")
    assert rc == 2 and one_line_error(err) and msg in err
    assert not (tmp_path / "res.json").exists()
