"""The solver on the realistic NLOS-heavy site (issue 9): link-level noise, order invariance,
tag heights, height honesty and the many-rejections warning, checked against the
simulator's truth."""

import numpy as np
import pytest

from app.core.topology import links

from tests.fixtures import scenarios
from app.core.topology.data import RangeData, canonical
from app.core.topology.pipeline import SolveOptions, solve_topology
from app.errors import InputError
from tests.bench import system_mc


def _shuffled(rd: RangeData, seed: int, flip: bool) -> RangeData:
    rng = np.random.default_rng(seed)
    p = rng.permutation(rd.n_rows)
    ids = rd.device_ids
    f = np.array([ids[k] for k in rd.from_index])[p]
    t = np.array([ids[k] for k in rd.to_index])[p]
    if flip:
        m = rng.uniform(size=p.size) < 0.5
        f, t = np.where(m, t, f), np.where(m, f, t)
    return RangeData.from_rows(list(f), list(t), rd.range_m[p])


def test_hodges_lehmann_is_the_median_of_pairwise_means():
    v = np.array([1.0, 2.0, 10.0])
    # Walsh averages: 1, 1.5, 5.5, 2, 6, 10 -> median 3.75
    assert links.hodges_lehmann(v) == pytest.approx(3.75)
    assert links.hodges_lehmann(np.array([4.0, 6.0])) == pytest.approx(5.0)


def test_canonical_order_sorts_devices_naturally_and_keeps_each_row():
    rd = RangeData.from_rows(["T1", "A10", "A2", "A2"], ["A10", "A2", "T1", "A10"],
                             [5.0, 3.0, 4.0, 3.1], lines=[2, 3, 4, 5])
    c = canonical(rd)
    assert c.device_ids == ("A2", "A10", "T1")
    rows = {(c.device_ids[a], c.device_ids[b], r, ln)
            for a, b, r, ln in zip(c.from_index, c.to_index, c.range_m, c.lines)}
    # anchors first, tag last; between anchors the lower id first; lines follow their rows
    assert rows == {("A10", "T1", 5.0, 2), ("A2", "A10", 3.0, 3), ("A2", "T1", 4.0, 4),
                    ("A2", "A10", 3.1, 5)}


@pytest.mark.parametrize("sigma", [None, 0.1])
def test_any_row_order_and_link_direction_give_the_same_result(sigma):
    sc = scenarios.industrial(3)
    opts = SolveOptions(sigma_uwb_m=sigma)
    base = solve_topology(sc.ranges, sc.survey, opts)
    for k in range(2):
        res = solve_topology(_shuffled(sc.ranges, k, flip=True), sc.survey, opts)
        assert set(res.ids) == set(base.ids)
        for d in base.ids:
            assert np.linalg.norm(res.position(d) - base.position(d)) < 0.005


def test_realistic_site_few_seeds():
    """Few-seed version of the benchmark (tests/bench/bench_system.py, realistic site)."""
    trials = [system_mc.site_trial(seed) for seed in range(1, 5)]
    s = system_mc.site_summary(trials)
    assert s["mirrored"] == 0
    # horizontal error close to the solver's own with only the truly good links
    assert s["rmse_xy_m"] < 1.5 * s["rmse_xy_good_m"]
    assert s["coverage"] >= 0.8
    assert s["recall"] > 0.8


def test_tag_height_helps_and_needs_a_survey():
    sc = scenarios.industrial(2)
    plain = solve_topology(sc.ranges, sc.survey)
    th = solve_topology(sc.ranges, sc.survey, SolveOptions(tag_height_m=1.5,
                                                          tag_height_std_m=0.02))
    tags = [d for d, r in zip(th.ids, th.roles) if r == "tag"]
    assert max(abs(th.position(d)[2] - 1.5) for d in tags) < 0.08
    free = [d for d, r in zip(th.ids, th.roles)
            if r == "anchor" and d not in set(sc.survey.ids)]

    def rms3(res):
        return np.sqrt(np.mean([np.sum((res.position(d) - sc.position(d)) ** 2)
                                for d in free]))
    assert rms3(th) < rms3(plain)
    assert th.options["tags_below"] is False
    with pytest.raises(InputError, match="needs a survey"):
        solve_topology(sc.ranges, None, SolveOptions(tag_height_m=1.5))


def test_mirror_ambiguous_anchor_heights_are_named_and_widened():
    # every tag stop at one height and an anchor with no ranges to other anchors: its height
    # is mirror-ambiguous across the tags' plane (its ranges fit both sides alike)
    sc = scenarios.industrial(2)
    rd = sc.ranges
    ids = rd.device_ids
    lone = "A6"
    keep = np.array([not (lone in (ids[a], ids[b]) and not (rd.is_tag[a] or rd.is_tag[b]))
                     for a, b in zip(rd.from_index, rd.to_index)])
    data = RangeData.from_rows([ids[k] for k in rd.from_index[keep]],
                               [ids[k] for k in rd.to_index[keep]], rd.range_m[keep])
    res = solve_topology(data, sc.survey, SolveOptions(tag_height_m=1.5,
                                                      tag_height_std_m=0.02))
    notes = [w for w in res.warnings if "mirror-ambiguous" in w]
    assert len(notes) == 1 and f"{lone} (z" in notes[0] and "survey the heights" in notes[0]
    z = res.position(lone)[2]
    # the reported 3-sigma height range covers the truth, whichever side was kept
    assert abs(z - sc.position(lone)[2]) < 3 * np.sqrt(res.marginal(lone)[2, 2])
    assert 3 * np.sqrt(res.marginal(lone)[2, 2]) > abs(2 * (z - 1.5))


def test_many_rejections_warn_with_the_likely_cause():
    sc = scenarios.industrial(1, nlos_fraction=0.4)
    res = solve_topology(sc.ranges, sc.survey)
    w = [x for x in res.warnings if "were rejected as outliers" in x]
    assert w and "NLOS-heavy" in w[0]
    # Gaussian ranges 15 times noisier than the given sigma: the sigma is the cause
    sc = scenarios.hall(3)
    rd = sc.ranges
    r = rd.range_m + np.random.default_rng(1).normal(0, 0.3, rd.n_rows)
    noisy = RangeData.from_rows([rd.device_ids[k] for k in rd.from_index],
                                [rd.device_ids[k] for k in rd.to_index], r)
    res = solve_topology(noisy, sc.survey, SolveOptions(sigma_uwb_m=0.02))
    w = [x for x in res.warnings if "were rejected as outliers" in x]
    assert w and "too small" in w[0]


def test_outlier_test_quantiles_are_the_chi2_and_normal_ones():
    from scipy import stats

    from app.core.topology import outliers

    act = np.ones(200, dtype=bool)
    assert outliers._bonferroni(act, 0.05) == pytest.approx(stats.norm.isf(0.05 / 400),
                                                            rel=1e-12)
