"""Topology discovery with geometric alignment against simulator ground truth."""

import numpy as np
import pytest

from tests.fixtures import scenarios
from app.core.topology.data import RangeData, Survey
from app.core.topology.pipeline import SolveOptions, solve_topology
from app.errors import CalibrationError, InputError
from tests.bench import system_mc as mc


def _rows(rd: RangeData):
    return ([rd.device_ids[k] for k in rd.from_index], [rd.device_ids[k] for k in rd.to_index],
            rd.range_m.copy())


def _free_errors(sc, res):
    full = {sc.survey.ids[k] for k in np.flatnonzero(sc.survey.full_rows)}
    return {d: res.position(d) - sc.position(d) for d in res.anchor_ids if d not in full}


def test_hall_gaussian_small_monte_carlo():
    s = mc.run_hall(16, 0.0, sigma_given=True, seed0=500)
    assert s.mirrored == 0
    assert s.rmse_over_crlb < 1.2
    assert s.coverage > 0.88
    assert s.false_mean <= 1.0


def test_hall_nlos_small_monte_carlo():
    s = mc.run_hall(16, 0.05, sigma_given=True, seed0=600)
    assert s.mirrored == 0
    assert s.recall >= 0.9
    assert s.false_mean <= 1.5
    assert s.rmse_over_crlb < 1.4
    assert s.coverage > 0.85


def test_rejected_ranges_are_reported_with_their_residuals():
    sc = scenarios.hall(21, nlos_fraction=0.05)
    res = solve_topology(sc.ranges, sc.survey, SolveOptions(sigma_uwb_m=0.05))
    assert res.outliers
    for o in res.outliers:
        d = np.linalg.norm(res.position(o.from_id) - res.position(o.to_id))
        assert o.residual_m == pytest.approx(o.range_m - d, abs=1e-9)
        assert abs(o.normalised) > 2.5
    found = {(o.from_id, o.to_id) for o in res.outliers}
    assert len(found & sc.nlos_pairs) >= len(sc.nlos_pairs) - 1


def test_a_tag_stop_that_cannot_be_checked_is_left_out():
    sc = scenarios.hall(22)
    f, t, r = _rows(sc.ranges)
    keep = [k for k in range(len(r)) if t[k] != "T3" or f[k] in ("A1", "A2", "A3", "A5")]
    f, t, r = [f[k] for k in keep], [t[k] for k in keep], r[keep]
    bad = [k for k in range(len(r)) if (f[k], t[k]) == ("A1", "T3")][0]
    r[bad] += 1.2
    res = solve_topology(RangeData.from_rows(f, t, r), sc.survey, SolveOptions(sigma_uwb_m=0.05))
    assert "T3" in res.unlocated and "T3" not in res.ids
    assert any(w.startswith("T3: its range to A1") and "left out" in w for w in res.warnings)
    assert not res.outliers
    assert max(np.linalg.norm(e) for e in _free_errors(sc, res).values()) < 0.6


def test_a_range_needed_to_locate_an_anchor_is_never_rejected():
    sc = scenarios.hall(22)
    f, t, r = _rows(sc.ranges)
    keep = [k for k in range(len(r))
            if "A6" not in (f[k], t[k]) or {f[k], t[k]} & {"A2", "A3", "T1", "T2"}]
    f, t, r = [f[k] for k in keep], [t[k] for k in keep], r[keep]
    bad = [k for k in range(len(r)) if (f[k], t[k]) == ("A6", "T1")][0]
    r[bad] += 1.2
    res = solve_topology(RangeData.from_rows(f, t, r), sc.survey, SolveOptions(sigma_uwb_m=0.05))
    assert res.per_device["A6"]["ranges"] == 4 and res.per_device["A6"]["rejected"] == 0
    assert any("needed to locate" in w and "A6" in w for w in res.warnings)


def test_without_survey_the_result_is_relative_with_a_fixed_gauge():
    sc = scenarios.hall(23, survey="none")
    res = solve_topology(sc.ranges, None, SolveOptions(sigma_uwb_m=0.05))
    assert res.relative and "relative" in res.frame and "origin" in res.frame
    ref = res.frame.split()[1]
    assert np.allclose(res.position(ref), 0.0)
    assert np.allclose(res.marginal(ref), 0.0)
    tags = [d for d, r in zip(res.ids, res.roles) if r == "tag"]
    assert all(res.position(t)[2] < 0 for t in tags)
    # distances are frame-free: compare every anchor pair with the truth
    a = res.anchor_ids
    for i in range(len(a)):
        for j in range(i + 1, len(a)):
            de = np.linalg.norm(res.position(a[i]) - res.position(a[j]))
            dt = np.linalg.norm(sc.position(a[i]) - sc.position(a[j]))
            assert abs(de - dt) < 0.5


def test_a_survey_typo_is_reported_and_left_out():
    sc = scenarios.hall(24)
    xyz = sc.survey.xyz_m.copy()
    row = sc.survey.ids.index("A3")
    xyz[row, 0] += 1.0
    bad = Survey.from_rows(sc.survey.ids, xyz, sc.survey.std_m, source="survey.csv")
    res = solve_topology(sc.ranges, bad, SolveOptions(sigma_uwb_m=0.05))
    assert any("probable typo" in w and "A3" in w and "surveyed x" in w for w in res.warnings)
    assert abs(res.position("A3")[0] - sc.position("A3")[0]) < 0.1


def test_height_only_survey_removes_most_vertical_uncertainty():
    out = {}
    for kind in ("corners", "corners+heights"):
        sc = scenarios.hall(25, survey=kind)
        res = solve_topology(sc.ranges, sc.survey, SolveOptions(sigma_uwb_m=0.05))
        out[kind] = np.mean([np.sqrt(res.marginal(d)[2, 2]) for d in ("A5", "A6", "A7", "A8")])
    assert out["corners+heights"] < out["corners"] / 3


def test_split_graph_and_devices_with_too_few_ranges_are_reported():
    sc = scenarios.hall(26)
    f, t, r = _rows(sc.ranges)
    # an island of four anchors and a tag ranged only among themselves, and a tag with 2 ranges
    island = np.array([[50, 0, 3], [60, 0, 3], [60, 8, 3.2], [50, 8, 2.8], [55, 4, 1.0]])
    names = ["B1", "B2", "B3", "B4", "TX1"]
    for i in range(5):
        for j in range(i + 1, 5):
            f.append(names[i])
            t.append(names[j])
            r = np.r_[r, np.linalg.norm(island[i] - island[j])]
    f += ["A1", "A2"]
    t += ["T99", "T99"]
    r = np.r_[r, [5.0, 6.0]]
    res = solve_topology(RangeData.from_rows(f, t, r), sc.survey, SolveOptions(sigma_uwb_m=0.05))
    assert any("split" in w for w in res.warnings)
    assert any(w.startswith("T99: ranges to only 2 devices") for w in res.warnings)
    assert {"T99", "B1", "B2", "B3", "B4", "TX1"} <= set(res.unlocated)
    assert "T99" not in res.ids


def test_coplanar_survey_warns_with_the_mirror_delta_chi2():
    sc = scenarios.hall(27, same_corner_height=True)
    res = solve_topology(sc.ranges, sc.survey, SolveOptions(sigma_uwb_m=0.05))
    warn = [w for w in res.warnings if "coplanar" in w]
    assert warn and "delta chi2" in warn[0]
    assert res.mirror_delta_chi2 < 50
    tags = [d for d, r in zip(res.ids, res.roles) if r == "tag"]
    assert all(res.position(t)[2] < 2.0 for t in tags)          # tags kept below the anchors
    assert max(np.linalg.norm(e) for e in _free_errors(sc, res).values()) < 0.6


def test_bad_surveys_are_input_errors():
    sc = scenarios.hall(28)
    ids, xyz = sc.survey.ids, sc.survey.xyz_m
    three = Survey.from_rows(ids[:3], xyz[:3], source="s.csv")
    with pytest.raises(InputError, match="3 located devices with x, y and z.*at least 4"):
        solve_topology(sc.ranges, three)
    line = np.array([[0.0, 0.0, 3.0], [5.0, 0.0, 3.0], [10.0, 0.0, 3.0], [15.0, 0.0, 3.0]])
    with pytest.raises(InputError, match="lie on one line"):
        solve_topology(sc.ranges, Survey.from_rows(ids, line, source="s.csv"))
    unknown = Survey.from_rows(list(ids[:3]) + ["A42"], xyz, source="s.csv")
    with pytest.raises(InputError, match=r"s.csv: row 4, column 'id': 'A42' does not appear"):
        solve_topology(sc.ranges, unknown)


def test_sigma_uwb_estimated_a_posteriori():
    est = []
    for seed in range(30, 38):
        sc = scenarios.hall(seed, nlos_fraction=0.05)
        res = solve_topology(sc.ranges, sc.survey)
        assert res.sigma_estimated
        est.append(res.sigma_uwb_m)
    assert np.mean(est) == pytest.approx(0.05, rel=0.12)


def _aggregated(rd: RangeData) -> RangeData:
    """One row per link (the median of its rows), as a pre-aggregating recorder writes."""
    f, t, r = _rows(rd)
    links = {}
    for a, b, v in zip(f, t, r):
        links.setdefault(tuple(sorted((a, b))), []).append(v)
    keys = list(links)
    return RangeData.from_rows([k[0] for k in keys], [k[1] for k in keys],
                               [np.median(links[k]) for k in keys])


def test_a_link_is_one_observation_raw_and_aggregated_rows_agree():
    # hall with 4 Gaussian rows per link, sigma given: the mean of 4 rows has sigma / 2
    sc = scenarios.hall(40, repeats=4)
    res = solve_topology(sc.ranges, sc.survey, SolveOptions(sigma_uwb_m=0.05))
    assert res.link_sigma_m < 0.02           # no link-to-link part in i.i.d. rows
    res2 = solve_topology(_aggregated(sc.ranges), sc.survey, SolveOptions(sigma_uwb_m=0.025))
    for d in res.ids:
        assert np.linalg.norm(res.position(d) - res2.position(d)) < 0.03
    # the realistic site: per-link errors, 2-140 rows per link, NLOS. (On some seeds one
    # link with a normalised residual near the threshold is decided differently, which moves
    # its devices by up to 0.16 m: see docs/system-calibration.md, Limits.)
    for seed in (2, 5):
        sc = scenarios.industrial(seed)
        raw = solve_topology(sc.ranges, sc.survey)
        agg = solve_topology(_aggregated(sc.ranges), sc.survey)
        # the link-to-link sigma is found (truth 0.065 m per LOS link) and rows do not count
        assert 0.04 < raw.link_sigma_m < 0.12
        assert raw.row_sigma_m == pytest.approx(0.026, rel=0.15)
        for d in raw.ids:
            e = raw.position(d) - agg.position(d)
            assert np.linalg.norm(e[:2]) < 0.03, d


def test_common_range_offset_is_estimated():
    sc = scenarios.hall(41)
    f, t, r = _rows(sc.ranges)
    data = RangeData.from_rows(f, t, r + 0.20)
    res = solve_topology(data, sc.survey, SolveOptions(sigma_uwb_m=0.05, range_offset=True))
    assert abs(res.range_offset_m - 0.20) < 3 * res.range_offset_std_m + 1e-3
    assert res.range_offset_std_m < 0.05
    plain = solve_topology(data, sc.survey, SolveOptions(sigma_uwb_m=0.05))
    err = max(np.linalg.norm(e) for e in _free_errors(sc, res).values())
    err_plain = max(np.linalg.norm(e) for e in _free_errors(sc, plain).values())
    assert err < err_plain


def test_progress_is_reported_and_stop_ends_early():
    sc = scenarios.hall(42)
    seen = []
    res = solve_topology(sc.ranges, sc.survey, progress=lambda f, text: seen.append(f))
    assert seen[0] == 0.0 and seen[-1] == 1.0 and seen == sorted(seen) and res.success
    stopped = solve_topology(sc.ranges, sc.survey, should_stop=lambda: True)
    assert not stopped.success and "stopped" in stopped.message


def test_warehouse_with_sparse_elimination():
    sc = scenarios.warehouse(3, n_tags=150)
    res = solve_topology(sc.ranges, sc.survey, SolveOptions(sigma_uwb_m=0.05))
    t = mc.evaluate(sc, res)
    assert not t.mirrored
    assert t.found >= 0.95 * t.n_nlos
    assert t.false_rej <= 0.01 * sc.ranges.n_rows
    # one trial: the anchors' heights share one weak "bowl" mode, so judge per anchor
    assert t.inside >= 0.85 * t.n_free
    xy = max(np.linalg.norm(res.position(d)[:2] - sc.position(d)[:2]) for d in res.anchor_ids)
    assert xy < 0.3


def test_too_few_anchors_cannot_be_solved():
    data = RangeData.from_rows(["A1", "A2", "A1", "A2", "A1", "A2"],
                               ["T1", "T1", "T2", "T2", "T3", "T3"], [3, 4, 5, 4, 3, 5])
    with pytest.raises(CalibrationError):
        solve_topology(data)


def _synthetic(anchors, tags, seed=0, sigma=0.05):
    rng = np.random.default_rng(seed)
    pos = np.vstack([anchors, tags])
    ids = [f"A{k + 1}" for k in range(len(anchors))] + [f"T{k + 1}" for k in range(len(tags))]
    f, t, r = [], [], []
    for i in range(len(ids)):
        for j in range(i + 1, len(ids)):
            if i >= len(anchors) and j >= len(anchors):
                continue
            f.append(ids[i])
            t.append(ids[j])
            r.append(np.linalg.norm(pos[i] - pos[j]) + rng.normal(0, sigma))
    sv = Survey.from_rows(ids[:4], anchors[:4] + rng.normal(0, 0.01, (4, 3)), np.full(4, 0.01))
    return RangeData.from_rows(f, t, r), sv, dict(zip(ids, pos))


def test_anchors_on_the_floor_put_the_tags_above_them():
    rng = np.random.default_rng(5)
    anchors = np.column_stack([rng.uniform(0, 10, 6), rng.uniform(0, 10, 6), rng.uniform(0, 0.3, 6)])
    tags = np.column_stack([rng.uniform(1, 9, 8), rng.uniform(1, 9, 8), rng.uniform(1, 3, 8)])
    data, sv, truth = _synthetic(anchors, tags)
    res = solve_topology(data, sv, SolveOptions(sigma_uwb_m=0.05))
    assert max(np.linalg.norm(res.position(d) - truth[d]) for d in res.ids) < 0.5
    assert any("above (below would be under the floor)" in w for w in res.warnings)


def test_anchors_at_one_height_without_tags_or_survey_is_a_clear_error():
    rng = np.random.default_rng(6)
    anchors = np.column_stack([rng.uniform(0, 20, 8), rng.uniform(0, 15, 8), np.full(8, 3.0)])
    data, _, _ = _synthetic(anchors, np.zeros((0, 3)))
    with pytest.raises(CalibrationError, match="survey the heights"):
        solve_topology(data)


def test_a_given_sigma_far_from_the_scatter_is_named_with_its_value_and_an_action():
    """Ranges with 0.02 m noise solved with sigma_UWB 0.10 m: chi2/dof about 0.04. The
    warning names the given 0.100 m (not the link model's b of 0) and the sigma that fits;
    the same ranges each carrying a std of 0.10 m: conservative figures, nothing to do, no
    warning."""
    sc = scenarios.hall(3, sigma_m=0.02)
    res = solve_topology(sc.ranges, sc.survey, SolveOptions(sigma_uwb_m=0.10))
    said = [w for w in res.warnings if "chi2 / dof" in w]
    assert len(said) == 1 and "sigma_UWB = 0.100 m" in said[0], res.warnings
    assert "better" in said[0] and "pessimistic" in said[0]
    fits = float(said[0].split("about ")[1].split(" m")[0])
    assert 0.012 <= fits <= 0.03  # the truth is 0.02 m
    own = RangeData.from_rows(*_rows(sc.ranges), std_m=np.full(sc.ranges.range_m.size, 0.10))
    res = solve_topology(own, sc.survey, SolveOptions(sigma_uwb_m=0.10))
    said = [w for w in res.warnings if "chi2 / dof" in w]
    assert said == [], res.warnings
