"""Outlier rejection with redundancy-normalised residuals (paper eq. 15, made sound).

The paper rejects ranges whose residual eps_ij = r_ij - |x_i - x_j| falls outside
+-3 sigma_UWB. A residual's variance is sigma^2 (1 - h) with h its leverage (h = j' N^-1 j,
whitened), so the test statistic here is w = eps / (sigma sqrt(1 - h)); a rejected range is
judged by its prediction error eps / (sigma sqrt(1 + h)). Each round refits by ordinary least
squares, rejects the worst range above the threshold in every neighbourhood (no two
rejections share a device in one round, because an outlier smears onto its neighbours),
re-admits rejected ranges that now fit, and repeats until nothing changes. A range is never
rejected when that would leave a device with fewer than ``min_ranges`` ranges.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Callable

import numpy as np

from app.core.topology import covariance as cov
from app.core.topology import geometry as geo
from app.core.topology import nls
from app.errors import CalibrationError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TestSettings:
    """Thresholds of the rejection loop (in units of the residual's standard deviation)."""

    reject: float = 3.0
    first_reject: float = 4.0
    survey_reject: float = 6.0
    readmit: float = 2.5
    min_ranges: int = 4
    max_rounds: int = 60
    max_readmissions: int = 2
    final_readmit: bool = True
    #: size of the global model test (sigma known): while the weighted sum of squares fits
    #: its chi2 distribution, only residuals beyond the Bonferroni bound of this size are
    #: rejected (Baarda's data snooping), so Gaussian data lose no good ranges by chance
    global_alpha: float | None = 0.05
    #: after a refit, rejections go several per round (one per neighbourhood) only while
    #: the worst normalised residual exceeds this; below it, one at a time
    batch_above: float = 6.0


def loss_is_plain(fit: nls.Fit) -> bool:
    """True when the last normal equations had 0/1 weights (a least-squares refit)."""
    w = fit.last_neq.weight
    return bool(np.all((w == 0.0) | (w == 1.0)))


def normalised(s: np.ndarray, leverage: np.ndarray, active: np.ndarray) -> np.ndarray:
    """Redundancy-normalised residuals: s / sqrt(1 - h) for active observations,
    s / sqrt(1 + h) (prediction error) for inactive ones; ``s`` whitened."""
    h = np.asarray(leverage)
    return np.where(active, s / np.sqrt(np.clip(1.0 - h, 1e-9, None)), s / np.sqrt(1.0 + h))


class Guard:
    """Which observations may be rejected without leaving a device under-determined."""

    def __init__(self, model: nls.Model, min_ranges: int, survey_xyz: np.ndarray | None):
        self.model = model
        self.min_ranges = min_ranges
        self.survey_xyz = survey_xyz  # (n, 3) surveyed values or NaN, for the gauge check
        self.npair = model.n_pairs

    def counts(self, active: np.ndarray) -> np.ndarray:
        m = self.model
        a = active[: self.npair]
        return np.bincount(np.r_[m.pair_p[a], m.pair_q[a]], minlength=m.n)

    def fully_surveyed(self, active: np.ndarray) -> np.ndarray:
        m = self.model
        a = active[self.npair:]
        got = np.zeros((m.n, 3), dtype=bool)
        got[m.sv_dev[a], m.sv_coord[a]] = True
        return got.all(axis=1)

    def devices(self, k: int) -> tuple[int, ...]:
        m = self.model
        if k < self.npair:
            return int(m.pair_p[k]), int(m.pair_q[k])
        return (int(m.sv_dev[k - self.npair]),)

    def can_reject(self, k: int, active: np.ndarray, counts: np.ndarray) -> bool:
        m = self.model
        if k < self.npair:
            full = self.fully_surveyed(active)
            return all(full[d] or counts[d] - 1 >= self.min_ranges for d in self.devices(k))
        dev = self.devices(k)[0]
        if counts[dev] < self.min_ranges:
            return False
        # Typos are rare: when many surveyed coordinates disagree, the ranges are biased
        # (or the site moved), and dropping the survey would hide that.
        n_sv = active.size - self.npair
        if np.sum(~active[self.npair:]) >= max(1, n_sv // 10):
            return False
        trial = active.copy()
        trial[k] = False
        full = np.flatnonzero(self.fully_surveyed(trial))
        if full.size < 3 or self.survey_xyz is None:
            return False
        plane = geo.fit_plane(self.survey_xyz[full])
        return bool(plane.spread_m[1] > 0.25)


def unverifiable_stops(model: nls.Model, x: np.ndarray, b: float, guard: Guard,
                       settings: TestSettings) -> dict[int, tuple[int, float]]:
    """Tag stops with a clear outlier at the robust estimate that cannot be rejected (the stop
    would keep fewer than ``min_ranges`` ranges). Such a stop cannot be checked: left in, its
    bad range would bend the anchors it sees. Returns {device: (observation, w)}."""
    act = np.ones(model.n_obs, dtype=bool)
    lin = nls.linearise(model, x, b)
    c = cov.covariance(cov.build(lin, act.astype(float)))
    w = normalised(lin.s, c.leverage, act)
    counts = guard.counts(act)
    full = guard.fully_surveyed(act)
    out: dict[int, tuple[int, float]] = {}
    cand = np.flatnonzero(np.abs(w[: model.n_pairs]) > settings.first_reject)
    for k in cand[np.argsort(-np.abs(w[cand]))]:
        for d in guard.devices(int(k)):
            if model.eliminate[d] and not full[d] and counts[d] - 1 < guard.min_ranges:
                out.setdefault(d, (int(k), float(w[k])))
    return out


@dataclass(eq=False)
class Cleaned:
    """Outcome of :func:`clean`: the final least-squares fit on the ``active`` observations,
    its linearisation and covariance, normalised residuals (n_obs,), observations that
    exceeded the threshold but could not be rejected (``blocked``), and the rounds run.
    ``weight``: IRLS weights when the final fit is a robust (M-) estimate (its ``cov`` is
    then the inverse of the weighted normal equations), else None (least squares)."""

    fit: nls.Fit
    active: np.ndarray
    lin: cov.Linearised
    cov: cov.Covariance
    w: np.ndarray
    blocked: np.ndarray
    rounds: int
    weight: np.ndarray | None = None


def _global_test_passes(lin: cov.Linearised, c: cov.Covariance, active: np.ndarray,
                        alpha: float) -> bool:
    """Global model test (sigma known): the sum of squared whitened residuals of the active
    observations is within its chi2 quantile of size ``alpha`` (dof: their redundancy)."""
    # scipy.special, not scipy.stats (which takes most of a second to import):
    # chdtri(dof, alpha) is the chi2 quantile exceeded with probability alpha
    from scipy.special import chdtri

    chi2 = float(np.sum(lin.s[active] ** 2))
    dof = float(np.sum(1.0 - c.leverage[active]))
    return dof > 0.5 and chi2 <= float(chdtri(dof, alpha))


def _bonferroni(active: np.ndarray, alpha: float) -> float:
    """Two-sided Bonferroni bound of size ``alpha`` over the active observations: only a
    residual that is extreme even for the largest of them exceeds it."""
    from scipy.special import ndtri

    return float(-ndtri(alpha / (2.0 * max(1, int(active.sum())))))


def _select(order: np.ndarray, active: np.ndarray, guard: Guard, blocked: np.ndarray,
            local: bool = True, protected: np.ndarray | None = None) -> list[int]:
    counts = guard.counts(active)
    touched = np.zeros(guard.model.n, dtype=bool) if protected is None else protected.copy()
    chosen = []
    for k in order:
        devs = guard.devices(int(k))
        if local and touched[list(devs)].any():
            if protected is not None and protected[list(devs)].any():
                blocked[k] = True
            continue
        if not guard.can_reject(int(k), active, counts):
            # its excess spreads onto the neighbours' residuals: they wait for this round
            blocked[k] = True
            if local:
                touched[list(devs)] = True
            continue
        active[k] = False
        for d in devs:
            counts[d] -= 1 if k < guard.npair else 0
            touched[d] = True
        chosen.append(int(k))
    return chosen


def clean(model: nls.Model, x: np.ndarray, b: float, guard: Guard, settings: TestSettings,
          sigma_hook: Callable[..., bool] | None = None,
          should_stop: Callable[[], bool] | None = None,
          active: np.ndarray | None = None, z_max: np.ndarray | None = None) -> Cleaned:
    """Run the rejection loop from a robust estimate ``x`` (n, 3), offset ``b``.

    ``sigma_hook(lin, cov, active, final)`` may re-estimate sigma_UWB (changing the model's
    pair sigmas) and returns True when it did; ``final`` is True once the set is settled. ``z_max`` keeps tag stops below the anchors in
    every refit (see nls.solve). Returns the final fit and its statistics.
    """
    act = np.ones(model.n_obs, dtype=bool) if active is None else active.copy()
    ever = np.zeros(model.n_obs, dtype=bool)
    readmitted = np.zeros(model.n_obs, dtype=int)
    lin = nls.linearise(model, x, b)
    c = cov.covariance(cov.build(lin, act.astype(float)))
    fit = None
    rounds = 0
    blocked = np.zeros(model.n_obs, dtype=bool)
    stuck = np.zeros(model.n_obs, dtype=bool)
    never = np.zeros(model.n_obs, dtype=bool)
    # Devices of clear outliers that cannot be rejected: the excess of such a range bends its
    # devices in every refit, so their other ranges are never judged by it.
    protected = np.zeros(model.n, dtype=bool)
    for rounds in range(1, settings.max_rounds + 1):
        if should_stop is not None and should_stop():
            break
        if sigma_hook is not None and sigma_hook(lin, c, act, False):
            lin = nls.linearise(model, x, b)
            c = cov.covariance(cov.build(lin, act.astype(float)))
        w = normalised(lin.s, c.leverage, act)
        blocked[:] = False
        # At the robust estimate (first round) residuals are not least-squares residuals:
        # only clear outliers go before the first refit.
        thr = np.full(model.n_obs, settings.reject if fit is not None else settings.first_reject)
        if fit is not None and settings.global_alpha:
            bonferroni = _bonferroni(act, settings.global_alpha)
            if sigma_hook is None and _global_test_passes(lin, c, act, settings.global_alpha):
                thr[:] = max(settings.reject, bonferroni)
            # NLOS and reflections only lengthen a range: a short one is rejected only
            # when it is extreme even for the largest of all residuals
            short = np.zeros(model.n_obs, dtype=bool)
            short[: model.n_pairs] = w[: model.n_pairs] < 0
            thr[short] = np.maximum(thr[short], bonferroni)
        # a surveyed coordinate is rejected only for a gross error (a typo), never for the
        # few-sigma disagreements that biased ranges produce
        thr[model.n_pairs:] = np.maximum(thr[model.n_pairs:], settings.survey_reject)
        cand = np.flatnonzero(act & (np.abs(w) > thr))
        order = cand[np.argsort(-np.abs(w[cand]), kind="stable")]
        if fit is not None and order.size and abs(w[order[0]]) < settings.batch_above:
            # Only marginal candidates left: they may be the smear of one another (or of
            # nothing at all), so the worst goes alone and the rest are judged again.
            order = order[:1]
        # a robust estimate does not smear an outlier onto its neighbours: no locality
        order = order[~never[order]]
        chosen = _select(order, act, guard, blocked, local=fit is not None,
                         protected=protected if fit is not None else None)
        if fit is None:
            for k in np.flatnonzero(blocked):
                protected[list(guard.devices(int(k)))] = True
            stuck = blocked.copy()
        ever[chosen] = True
        back = np.flatnonzero(~act & ever & (np.abs(w) < settings.readmit)
                              & (readmitted < settings.max_readmissions))
        back = np.setdiff1d(back, chosen)
        act[back] = True
        readmitted[back] += 1
        if fit is not None and not chosen and not back.size:
            break
        try:
            # intermediate refits only feed the test: 0.1 mm is plenty
            f_new = nls.solve(model, x, b, active=act, z_max=z_max, xtol_m=1e-4, ftol=1e-8,
                              should_stop=should_stop)
            l_new = nls.linearise(model, f_new.x, f_new.offset_m)
            if (f_new.last_neq is not None and f_new.last_damping < 1e-6
                    and loss_is_plain(f_new)):
                # leverages from the last step's factorisation: moved < 0.1 mm since
                c_new = cov.covariance(f_new.last_neq, f_new.last_damping)
            else:
                c_new = cov.covariance(cov.build(l_new, act.astype(float)))
        except CalibrationError:
            # the rejections left some coordinate undetermined (a device whose remaining
            # ranges are degenerate): they go back and are never tried again
            log.debug("rejecting %s leaves the geometry undetermined: kept", chosen)
            act[chosen] = True
            act[back] = False
            readmitted[back] -= 1
            never[chosen] = True
            blocked[chosen] = True
            if not chosen:
                break
            continue
        fit, lin, c = f_new, l_new, c_new
        x, b = fit.x, fit.offset_m
    if sigma_hook is not None:
        sigma_hook(lin, c, act, True)
    fit = nls.solve(model, x, b, active=act, z_max=z_max, should_stop=should_stop)
    lin = nls.linearise(model, fit.x, fit.offset_m)
    c = cov.covariance(cov.build(lin, act.astype(float)))
    w = normalised(lin.s, c.leverage, act)
    if settings.final_readmit:
        # Hysteresis ends here: a rejected range whose prediction error is now inside the
        # test threshold is consistent with the rest and comes back, if it stays inside.
        back = np.flatnonzero(~act & ever & (np.abs(w) < settings.reject))
        if back.size:
            trial = act.copy()
            trial[back] = True
            f2 = nls.solve(model, fit.x, fit.offset_m, active=trial, z_max=z_max,
                           should_stop=should_stop)
            l2 = nls.linearise(model, f2.x, f2.offset_m)
            c2 = cov.covariance(cov.build(l2, trial.astype(float)))
            w2 = normalised(l2.s, c2.leverage, trial)
            if np.all(np.abs(w2[back]) <= settings.reject):
                act, fit, lin, c, w = trial, f2, l2, c2, w2
    if rounds:
        blocked = blocked | (stuck & act)
    return Cleaned(fit=fit, active=act, lin=lin, cov=c, w=w, blocked=blocked, rounds=rounds)
