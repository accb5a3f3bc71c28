"""Per-device range offsets (app.core.topology.offsets) against the simulator's truth."""

from dataclasses import replace

import numpy as np
import pytest

from app.core.topology import offsets as device_offsets

from tests.fixtures import scenarios
from app.core.topology.pipeline import SolveOptions, solve_topology


def _with_offsets(sc, offsets: dict[str, float]):
    rd = sc.ranges
    per = np.array([offsets.get(device_offsets.device_of(d), 0.0) for d in rd.device_ids])
    return replace(rd, range_m=rd.range_m + per[rd.from_index] + per[rd.to_index])


def test_device_of_maps_a_stop_to_its_tag():
    assert device_offsets.device_of("T1@3") == "T1"
    assert device_offsets.device_of("A4") == "A4"


@pytest.mark.parametrize("seed", [1, 2])
def test_anchor_offsets_come_out_within_their_std(seed):
    sc = scenarios.hall(seed)
    rng = np.random.default_rng(seed)
    anchors = [d for d, t in zip(sc.ranges.device_ids, sc.ranges.is_tag) if not t]
    truth = {a: float(v) for a, v in zip(anchors, rng.uniform(-0.15, 0.15, len(anchors)))}
    data = _with_offsets(sc, truth)
    plain = solve_topology(data, sc.survey, SolveOptions(sigma_ga_m=sc.sigma_ga_m))
    res = solve_topology(data, sc.survey, SolveOptions(sigma_ga_m=sc.sigma_ga_m,
                                                      device_offsets=True))
    est = {o.device_id: o for o in res.device_offsets.offsets}
    for a, v in truth.items():
        o = est[a]
        assert o.identifiable  # anchor-to-anchor ranges make each anchor's offset its own
        assert abs(o.offset_m - v) <= max(3 * o.std_m, 0.02), (a, o, v)
    free = [d for d in anchors if d not in set(sc.survey.ids)]

    def err(r):
        return np.sqrt(np.mean([np.sum((r.position(d) - sc.position(d)) ** 2) for d in free]))
    assert err(res) < err(plain)


def test_anchor_to_tag_ranges_only_name_the_offsets_not_identifiable_alone():
    sc = scenarios.hall(3)
    rd = sc.ranges
    keep = rd.is_tag[rd.from_index] != rd.is_tag[rd.to_index]
    idx = np.flatnonzero(keep)
    data = replace(rd, from_index=rd.from_index[idx], to_index=rd.to_index[idx],
                   range_m=rd.range_m[idx] + 0.2, std_m=rd.std_m[idx], rssi_dbm=rd.rssi_dbm[idx],
                   lines=None if rd.lines is None else rd.lines[idx])
    res = solve_topology(data, sc.survey, SolveOptions(sigma_ga_m=sc.sigma_ga_m,
                                                      device_offsets=True))
    est = res.device_offsets
    assert set(est.not_identifiable) == {device_offsets.device_of(d) for d in res.ids}
    assert any("not identifiable" in w for w in res.warnings)
    # the link sums stay determined: their mean is the +0.2 m added to every range
    assert abs(est.mean_link_offset_m - 0.2) <= max(3 * est.mean_link_offset_std_m, 0.03)
