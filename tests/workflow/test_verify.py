"""Verification points (app.workflow.verify) on a synthetic hall: truth is the hall's layout."""

from __future__ import annotations

import numpy as np
import pytest

from tests.fixtures import scenarios
from app.errors import InputError
from app.workflow import verify
from app.workflow.solver import solve

SIGMA_ONE_M = 0.03
N_RANGES = 60


def _commissioned(seed=5):
    sc = scenarios.hall(seed, survey="corners+heights", repeats=10, sigma_m=0.05)
    return sc, solve(sc.ranges, sc.survey, sigma_uwb_m=sc.sigma_uwb_m)


def _ranges(rng, anchors_true, ids, point):
    out = {}
    for a, p in zip(ids, anchors_true):
        d = np.linalg.norm(p - point) + rng.normal(0.0, SIGMA_ONE_M, N_RANGES)
        out[a] = (float(d.mean()), float(d.std(ddof=1)), N_RANGES)
    return out


def _points(rng, n=40):
    return np.column_stack([rng.uniform(2, 18, n), rng.uniform(2, 13, n), rng.uniform(0.8, 1.5, n)])


def test_on_a_good_site_nine_in_ten_points_lie_inside_their_3_sigma():
    sc, res = _commissioned()
    ids = list(res.anchor_ids)
    truth = np.array([sc.position(a) for a in ids])
    rng = np.random.default_rng(1)
    checks = [verify.check_point(res, f"P{k}", p, 0.005, _ranges(rng, truth, ids, p), SIGMA_ONE_M)
              for k, p in enumerate(_points(rng))]
    share = np.mean([c.passed for c in checks])
    assert share >= 0.9
    for c in checks:
        assert c.error_h_m == pytest.approx(np.hypot(*(np.array(c.measured_m) - c.truth_m)[:2]))
        assert 0 < c.sigma3_h_m < 0.2


def test_one_anchor_off_by_30_cm_fails_the_points_near_it():
    sc, res = _commissioned()
    ids = list(res.anchor_ids)
    truth = np.array([sc.position(a) for a in ids])
    k = ids.index("A2")
    now = truth.copy()
    u = np.array([-1.0, 1.0]) / np.sqrt(2)  # from the corner towards the hall
    now[k, :2] += 0.3 * u  # the anchor is not where the result says
    rng = np.random.default_rng(2)
    pts = _points(rng, 60)
    checks = [verify.check_point(res, f"P{j}", p, 0.005, _ranges(rng, now, ids, p), SIGMA_ONE_M)
              for j, p in enumerate(pts)]
    dist = np.hypot(*(pts[:, :2] - truth[k, :2]).T)
    # near A2 along its displacement the A2 range is off by up to 0.3 m; across it, hardly
    along = np.abs(((pts[:, :2] - truth[k, :2]) / dist[:, None]) @ u)
    near = [c for c, d, a in zip(checks, dist, along) if d < 8.0 and a > 0.5]
    assert len(near) >= 3
    assert all(not c.passed for c in near), [(c.id, c.error_h_m, c.note) for c in near]
    # where a range had to be left out, it is A2's, and the point says so
    noted = [c.note for c in checks if c.note]
    assert noted and np.mean(["A2" in n for n in noted]) >= 0.9, noted


def test_points_files_are_checked_at_the_boundary(tmp_path):
    cases = {"dup.csv": ("id,x,y,z\nP1,1,1,1\nP1,2,2,1\n", "row 2"),
             "bad.csv": ("id,x,y,z\nP/1,1,1,1\n", "not a point id"),
             "cm.csv": ("id,x,y,z\nP1,100,100,120\nP2,900,500,110\n", "typed in cm")}
    for name, (text, part) in cases.items():
        p = tmp_path / name
        p.write_text(text)
        with pytest.raises(InputError, match=part):
            verify.read_points(p)
    p = tmp_path / "ok.csv"
    p.write_text("id,x,y,z,std_m\nP1,1,2,1.2,\nP2,3,4,1.0,0.02\n")
    pts = verify.read_points(p)
    assert pts.ids == ("P1", "P2") and pts.std_m.tolist() == [verify.TAPE_STD_M, 0.02]
