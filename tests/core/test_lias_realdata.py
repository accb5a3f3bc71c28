"""Real data: the LIAS hall (anchor-to-tag ranges only, 4 corner anchors surveyed). The
other 4 anchors are compared with the README's survey. The links carry a +0.17..0.21 m
median bias with a per-device signature, so the bounds are those of biased real data."""

import numpy as np
import pytest

from app.core.topology.data import Survey
from app.core.topology.pipeline import SolveOptions, solve_topology
from tests.bench import lias


@pytest.fixture(scope="module")
def ranges(realdata):
    return lias.load(realdata, every=100)


def _errors(res):
    out = {}
    for a in range(8):
        d = f"A{a}"
        if d not in lias.SURVEYED:
            out[d] = res.position(d) - lias.ANCHORS_M[a]
    return out


def test_four_surveyed_corners_place_the_other_anchors_horizontally(ranges):
    res = solve_topology(ranges, lias.survey())
    assert res.success and not res.relative
    errs = _errors(res)
    assert max(np.linalg.norm(e[:2]) for e in errs.values()) < 0.3
    # tags 7 cm below anchors 1.04 m high: the heights are nearly unobservable and biased
    # ranges push them down; the predicted vertical uncertainty says so
    for d, e in errs.items():
        assert 3 * np.sqrt(res.marginal(d)[2, 2]) > 0.2
    assert any("per-link biases" in w for w in res.warnings)
    assert any("coplanar" in w for w in res.warnings)


def test_heights_and_a_common_offset_absorb_the_link_bias(ranges):
    ids = list(lias.survey(heights_too=True).ids)
    sv = lias.survey(heights_too=True)
    tags = [d for d in ranges.device_ids if d.startswith("T")]
    # trolley tags at about 0.97 m, known to +-5 cm
    full = Survey.from_rows(ids + tags,
                            np.vstack([sv.xyz_m, np.tile([np.nan, np.nan, 0.97], (len(tags), 1))]),
                            np.r_[sv.std_m, np.full(len(tags), 0.05)])
    res = solve_topology(ranges, full, SolveOptions(range_offset=True))
    assert 0.12 < res.range_offset_m < 0.25          # the README's median link error
    errs = _errors(res)
    assert max(np.linalg.norm(e[:2]) for e in errs.values()) < 0.2
    truth = lias.tag_truth_xy()
    tag_err = [np.linalg.norm(res.position(t)[:2] - truth[t]) for t in tags]
    assert np.sqrt(np.mean(np.square(tag_err))) < 0.15
