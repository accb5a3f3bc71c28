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
    assert s["coverage"] >= 0.9         # seeds 1-4: 95.8 % (sandwich covariance)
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


def test_folded_site_is_solved_again_from_tag_stops_at_one_height():
    # seed 51: NLOS ranges scatter the start's tag heights by metres; the robust pass pinned
    # them to the tags-below bound and the refits folded the east half of the site across the
    # surveyed anchors' plane (tags 3 m above the truth, the whole site nearer its mirror)
    from app.core.topology import geometry as geo

    sc = scenarios.industrial(51)
    res = solve_topology(sc.ranges, sc.survey, SolveOptions(sigma_ga_m=sc.sigma_ga_m))
    truth = np.array([sc.position(d) for d in res.ids])
    full = [d for d, f in zip(sc.survey.ids, sc.survey.full_rows) if f]
    plane = geo.fit_plane(np.array([sc.position(d) for d in full]))
    assert (np.linalg.norm(res.positions_m - truth)
            < np.linalg.norm(res.positions_m - plane.reflect(truth)))
    tags = np.array([r == "tag" for r in res.roles])
    # every tag stop below the surveyed anchors (truth: 1.5 m, the survey plane near 3.2 m)
    assert np.all(plane.height(res.positions_m[tags]) < 0)


def test_sandwich_covariance_covers_a_device_whose_links_are_biased():
    """Monte Carlo against the true positions: A5's links carry a persistent +-0.25 m error
    that the link sigma (0.05 m) does not know. The Laplace covariance then almost never
    covers A5 in 3 sigma; the sandwich (never narrower than it) mostly does, and where the
    model is right it stays near the Laplace coverage (97 % expected in 3-D)."""
    from app.core.topology import covariance as cov
    from app.core.topology import nls
    from app.core.topology import robust_cov

    rng = np.random.default_rng(4)
    anchors = np.array([[0, 0, 3], [10, 0, 3], [10, 8, 3], [0, 8, 3], [5, 4, 2.5]], float)
    nt, trials = 40, 20
    p, q = (a.ravel() for a in np.meshgrid(np.arange(5), np.arange(5, 5 + nt), indexing="ij"))
    sv_dev, sv_coord = np.repeat(np.arange(4), 3), np.tile(np.arange(3), 4)
    inside = {("biased", "laplace"): 0, ("biased", "sandwich"): 0,
              ("gaussian", "laplace"): 0, ("gaussian", "sandwich"): 0}
    for _ in range(trials):
        tags = np.column_stack([rng.uniform(1, 9, nt), rng.uniform(1, 7, nt),
                                rng.uniform(0.8, 1.6, nt)])
        x = np.vstack([anchors, tags])
        d = np.linalg.norm(x[p] - x[q], axis=1)
        for case, bias in (("biased", np.where(p == 4, 0.25 * rng.choice([-1, 1], p.size), 0)),
                           ("gaussian", np.zeros(p.size))):
            m = nls.Model(n=5 + nt, pair_p=p, pair_q=q,
                          pair_r_m=d + bias + rng.normal(0, 0.05, p.size),
                          pair_sigma_m=np.full(p.size, 0.05), sv_dev=sv_dev, sv_coord=sv_coord,
                          sv_value_m=x[sv_dev, sv_coord], sv_sigma_m=np.full(12, 0.01),
                          free=np.ones((5 + nt, 3), dtype=bool),
                          eliminate=np.r_[np.zeros(5, bool), np.ones(nt, bool)])
            fit = nls.solve(m, x)
            lin = nls.linearise(m, fit.x, fit.offset_m)
            act = np.ones(m.n_obs, dtype=bool)
            c = cov.covariance(cov.build(lin, act.astype(float)))
            s = robust_cov.sandwich(m, lin, c, act)
            # never narrower than the Laplace covariance
            assert np.linalg.eigvalsh(s.cov_kk - c.cov_kk).min() > -1e-12
            e = fit.x[4] - x[4]
            for name, cc in (("laplace", c), ("sandwich", s)):
                inside[case, name] += int(e @ np.linalg.solve(cc.cov_kk[12:15, 12:15], e) <= 9)
    assert inside["biased", "laplace"] <= 0.3 * trials
    assert inside["biased", "sandwich"] >= 0.6 * trials
    assert inside["gaussian", "sandwich"] >= 0.9 * trials


def test_nlos_heavy_site_lets_the_hidden_excesses_go(monkeypatch):
    """On the realistic site (a quarter of the links NLOS, 4 % with a hidden +0.12..0.25 m)
    the final one-sided Cauchy pass over the inliers brings the free anchors closer to the
    truth than the least-squares fit of the same inliers; a hall without NLOS is left as the
    least-squares fit (nothing rejected, so it does not count as NLOS-heavy)."""
    from app.core.topology import robust_cov

    def free_sq(res, sc):
        full = set(sc.survey.ids)
        return sum(float(np.sum((res.position(d) - sc.position(d))[:2] ** 2))
                   for d, r in zip(res.ids, res.roles) if r == "anchor" and d not in full)

    scs = [scenarios.industrial(seed) for seed in range(1, 5)]
    with_pass = sum(free_sq(solve_topology(sc.ranges, sc.survey), sc) for sc in scs)
    monkeypatch.setattr(robust_cov, "NLOS_HEAVY_SHARE", 2.0)      # never NLOS-heavy
    without = sum(free_sq(solve_topology(sc.ranges, sc.survey), sc) for sc in scs)
    assert with_pass < 0.95 * without        # seeds 1-4: 0.135 against 0.150 m^2
    monkeypatch.setattr(robust_cov, "NLOS_HEAVY_SHARE", 0.1)
    hall = scenarios.hall(1000, nlos_fraction=0.0)
    seen = []
    real = robust_cov.downweight_long

    def spy(model, done, should_stop=None):
        out = real(model, done, should_stop)
        seen.append(out is done)
        return out
    monkeypatch.setattr(robust_cov, "downweight_long", spy)
    solve_topology(hall.ranges, hall.survey, SolveOptions(sigma_ga_m=hall.sigma_ga_m))
    assert seen == [True]
