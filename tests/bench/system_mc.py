"""Monte Carlo evaluation of the topology pipeline on synthetic sites (tests and benchmarks).

Per trial, with the true geometry of the trial:
* CRLB: the trace of the free-anchor block of the inverse Fisher information J'WJ at the
  true positions, using every ranged pair (sigma / sqrt(rows)) and the survey (sigma_GA),
  so the same alignment constraints as the solve (no extra gauge: the survey fixes it);
  NLOS pairs count as if they were good, so the bound is the one of the complete data.
* squared error: sum over free anchors (not surveyed in x, y and z) of |x^ - x|^2.
* coverage: a free anchor counts when its error d satisfies d' C^-1 d <= 9 with C its
  3 x 3 marginal covariance from the solve (chi2 with 3 dof: 97.07 %).
* outliers: a true NLOS pair counts as found when it is among the rejected pairs; every
  other rejected pair is a false rejection.
* mirrored: the estimate (all located devices) is closer to the mirror image of the truth
  across the surveyed anchors' plane than to the truth.
Summary: RMSE / CRLB = sqrt(sum of squared errors / trials) / sqrt(sum of CRLB traces /
trials) (equivalently per free-anchor coordinate).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from app.core.topology import covariance as cov
from app.core.topology import geometry as geo
from app.core.topology import nls
from tests.fixtures import scenarios
from app.core.topology.data import pair_table
from app.core.topology.pipeline import SolveOptions, TopologyResult, solve_topology

CHI2_3DOF_9 = 0.9707091134651118


def crlb_trace(sc: scenarios.Scenario, free_ids: list[str]) -> float:
    """Trace of the CRLB of the free anchors' positions [m^2] (see module docstring)."""
    rd = sc.ranges
    ids = rd.device_ids
    truth = np.array([sc.position(d) for d in ids])
    pairs = pair_table(rd)
    sig = sc.sigma_uwb_m / np.sqrt(pairs.count)
    dev, coord, val, ss = sc.survey.coordinates(ids, sc.sigma_ga_m)
    model = nls.Model(n=len(ids), pair_p=pairs.i, pair_q=pairs.j, pair_r_m=pairs.median_m,
                      pair_sigma_m=sig, sv_dev=dev, sv_coord=coord,
                      sv_value_m=val, sv_sigma_m=ss,
                      free=np.ones((len(ids), 3), dtype=bool), eliminate=rd.is_tag.copy())
    lin = nls.linearise(model, truth)
    c = cov.covariance(cov.build(lin, np.ones(model.n_obs)))
    kcol = model.layout()["kcol"]
    idx = np.concatenate([kcol[ids.index(d)] for d in free_ids])
    return float(np.trace(c.cov_kk[np.ix_(idx, idx)]))


@dataclass
class Trial:
    sq_err_m2: float
    crlb_m2: float
    inside: int
    n_free: int
    found: int
    n_nlos: int
    false_rej: int
    mirrored: bool
    max_err_m: float
    sigma_m: float


@dataclass
class Summary:
    trials: list = field(default_factory=list)

    def add(self, t: Trial) -> None:
        self.trials.append(t)

    @property
    def rmse_over_crlb(self) -> float:
        return float(np.sqrt(sum(t.sq_err_m2 for t in self.trials)
                             / sum(t.crlb_m2 for t in self.trials)))

    @property
    def coverage(self) -> float:
        return sum(t.inside for t in self.trials) / max(1, sum(t.n_free for t in self.trials))

    @property
    def recall(self) -> float:
        n = sum(t.n_nlos for t in self.trials)
        return sum(t.found for t in self.trials) / n if n else float("nan")

    @property
    def false_mean(self) -> float:
        return float(np.mean([t.false_rej for t in self.trials]))

    @property
    def false_max(self) -> int:
        return max(t.false_rej for t in self.trials)

    @property
    def mirrored(self) -> int:
        return sum(t.mirrored for t in self.trials)

    @property
    def max_err_m(self) -> float:
        return max(t.max_err_m for t in self.trials)


def evaluate(sc: scenarios.Scenario, res: TopologyResult) -> Trial:
    """Score one solve against the scenario's truth (see module docstring)."""
    full = set(sc.survey.ids[k] for k in np.flatnonzero(sc.survey.full_rows))
    free_ids = [d for d, r in zip(res.ids, res.roles) if r == "anchor" and d not in full]
    truth = np.array([sc.position(d) for d in res.ids])
    err = res.positions_m - truth
    inside = 0
    sq = 0.0
    for d in free_ids:
        k = res.ids.index(d)
        e = err[k]
        sq += float(e @ e)
        inside += int(e @ np.linalg.solve(res.marginals_m2[k], e) <= 9.0)
    rejected = {(o.from_id, o.to_id) for o in res.outliers if o.coord is None}
    nlos = set(sc.nlos_pairs)
    plane = geo.fit_plane(np.array([sc.position(d) for d in full]))
    mirror = plane.reflect(truth)
    mirrored = (np.linalg.norm(res.positions_m - mirror) < np.linalg.norm(err))
    return Trial(sq_err_m2=sq, crlb_m2=crlb_trace(sc, free_ids), inside=inside,
                 n_free=len(free_ids), found=len(rejected & nlos), n_nlos=len(nlos),
                 false_rej=len(rejected - nlos), mirrored=bool(mirrored),
                 max_err_m=float(np.abs(err).max()), sigma_m=res.sigma_uwb_m)


def run_hall(trials: int, nlos_fraction: float, sigma_given: bool, seed0: int = 1000,
             **hall_kw) -> Summary:
    """``trials`` hall solves with seeds seed0, seed0 + 1, ...; sigma_UWB given (the true
    0.05 m) or estimated a posteriori."""
    out = Summary()
    for k in range(trials):
        sc = scenarios.hall(seed0 + k, nlos_fraction=nlos_fraction, **hall_kw)
        opts = SolveOptions(sigma_uwb_m=sc.sigma_uwb_m if sigma_given else None,
                            sigma_ga_m=sc.sigma_ga_m)
        res = solve_topology(sc.ranges, sc.survey, opts)
        out.add(evaluate(sc, res))
    return out


@dataclass
class SiteTrial:
    """One solve of the realistic site: squared horizontal / 3-D error of the free anchors,
    the same with the truly good links only, 3-sigma coverage, mirrored flag, outliers."""

    sq_xy_m2: float
    sq_xy_good_m2: float
    sq_3d_m2: float
    inside: int
    n_free: int
    mirrored: bool
    found: int
    n_nlos: int
    false_rej: int


def good_links_only(sc: scenarios.Scenario):
    """The scenario's ranges without the rows of links that carry an NLOS excess."""
    from app.core.topology.data import RangeData

    rd = sc.ranges
    ids = rd.device_ids
    bad = {frozenset(p) for p in sc.nlos_pairs}
    keep = np.array([frozenset((ids[a], ids[b])) not in bad
                     for a, b in zip(rd.from_index, rd.to_index)])
    return RangeData.from_rows([ids[k] for k in rd.from_index[keep]],
                               [ids[k] for k in rd.to_index[keep]], rd.range_m[keep],
                               source="<good links>")


def _free_xy(sc, res, free_ids):
    sq_xy = sq = 0.0
    inside = 0
    for d in free_ids:
        e = res.position(d) - sc.position(d)
        sq_xy += float(e[:2] @ e[:2])
        sq += float(e @ e)
        inside += int(e @ np.linalg.solve(res.marginal(d), e) <= 9.0)
    return sq_xy, sq, inside


def site_trial(seed: int, opts: SolveOptions | None = None, **kw) -> SiteTrial:
    """Solve the realistic site of ``seed`` with all links and with the good links only."""
    sc = scenarios.industrial(seed, **kw)
    opts = opts or SolveOptions(sigma_ga_m=sc.sigma_ga_m)
    res = solve_topology(sc.ranges, sc.survey, opts)
    good = solve_topology(good_links_only(sc), sc.survey, opts)
    full = set(sc.survey.ids[k] for k in np.flatnonzero(sc.survey.full_rows))
    free_ids = [d for d, r in zip(res.ids, res.roles) if r == "anchor" and d not in full]
    sq_xy, sq, inside = _free_xy(sc, res, free_ids)
    gfree = [d for d in free_ids if d in good.ids]
    g_xy, _, _ = _free_xy(sc, good, gfree)
    g_xy *= len(free_ids) / max(1, len(gfree))
    truth = np.array([sc.position(d) for d in res.ids])
    plane = geo.fit_plane(np.array([sc.position(d) for d in full]))
    mirrored = bool(np.linalg.norm(res.positions_m - plane.reflect(truth))
                    < np.linalg.norm(res.positions_m - truth))
    rejected = {frozenset((o.from_id, o.to_id)) for o in res.outliers if o.coord is None}
    nlos = {frozenset(p) for p in sc.nlos_pairs}
    return SiteTrial(sq_xy_m2=sq_xy, sq_xy_good_m2=g_xy, sq_3d_m2=sq, inside=inside,
                     n_free=len(free_ids), mirrored=mirrored, found=len(rejected & nlos),
                     n_nlos=len(nlos), false_rej=len(rejected - nlos))


def site_summary(trials: list[SiteTrial]) -> dict:
    nf = sum(t.n_free for t in trials)
    return dict(
        rmse_xy_m=float(np.sqrt(sum(t.sq_xy_m2 for t in trials) / nf)),
        rmse_xy_good_m=float(np.sqrt(sum(t.sq_xy_good_m2 for t in trials) / nf)),
        rmse_3d_m=float(np.sqrt(sum(t.sq_3d_m2 for t in trials) / nf)),
        coverage=sum(t.inside for t in trials) / nf,
        mirrored=sum(t.mirrored for t in trials),
        recall=sum(t.found for t in trials) / max(1, sum(t.n_nlos for t in trials)),
        false_mean=float(np.mean([t.false_rej for t in trials])))


def median_ls_reference(sc: scenarios.Scenario) -> np.ndarray:
    """The plain reference of issue 9: one median per link, equal weights, ordinary least
    squares with the survey, no outlier test, from the solver's own mirror-safe start.
    Returns positions (n, 3) in the order of ``sc.ranges.device_ids``."""
    from app.core.topology import links
    from app.core.topology import start as ts
    from app.core.topology.initialise import relative_positions
    from app.core.topology.checks import prepare

    prep = prepare(sc.ranges, sc.survey, sc.sigma_ga_m)
    prep.links = links.build(prep.data, prep.pairs, None)
    x0 = relative_positions(prep.n, prep.pairs.i, prep.pairs.j, prep.pairs.median_m,
                            prep.is_tag)
    full = prep.full_survey_dev
    rot, t = geo.kabsch(x0[full], prep.survey_xyz[full])
    start = x0 @ rot.T + t
    if not ts.plausible_side(start, prep):
        start = geo.fit_plane(prep.survey_xyz[full]).reflect(start)
    model = ts.make_model(prep, 0.1, np.ones((prep.n, 3), dtype=bool), False)
    model.pair_r_m = prep.pairs.median_m.copy()
    model.pair_sigma_m = np.full(prep.pairs.size, 0.1)
    x = nls.solve(model, start).x
    out = np.full((sc.ranges.n_devices, 3), np.nan)
    for k, d in enumerate(prep.ids):
        out[sc.ranges.device_ids.index(d)] = x[k]
    return out
