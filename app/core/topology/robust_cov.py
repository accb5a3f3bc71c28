"""The final fit and an honest covariance when the link model is not the whole truth.

:func:`downweight_long`: on NLOS-heavy sites the inliers are refitted with a one-sided
redescending loss (the small hidden excesses no test can single out). :func:`sandwich`: the
covariance.

The Laplace covariance N^-1 (N = J' W J, rows whitened) is right when every inlier link's
error is zero-mean with the modelled sigma. On an NLOS-heavy site the inliers still hold
links with a hidden excess (+0.1..0.3 m that the geometry cannot reveal) and the link-to-link
errors are not one Gaussian: the devices such links bend are further off than N^-1 says.
The sandwich (heteroscedasticity-consistent, HC3) covariance

    C_s = N^-1 (J' D J) N^-1,   D = diag(s_i^2 / (1 - h_i)^2)   (active range rows)

replaces each link's modelled variance by its own squared residual, corrected for leverage
as the jackknife does (HC3, the small-sample choice: a tag stop has a dozen links for its 3
coordinates, so a link's own residual hides much of its error). Survey rows keep their
given sigma (D = 1). The covariance reported is the larger of the two: N^-1 plus the
positive part of C_s - N^-1 (its negative part is the sandwich's own noise where the model
is right; a result must never look better than the model says).

It is applied where the link sigma is estimated (app.core.topology.pipeline): that is where the
link model is itself a fit to residuals and per-link persistent errors show. A given sigma
with one row per link is the user's statement of the noise and keeps its Laplace covariance.

The products use the sparse Jacobian; the inverse and the positive part are dense (p^3 for
p unknowns): used up to :data:`MAX_UNKNOWNS`; larger sites keep the Laplace covariance (a
documented limit).
"""

from __future__ import annotations

import logging

import numpy as np
import scipy.sparse as sp

from app.core.topology import covariance as cov
from app.core.topology import nls
from app.core.topology import outliers

log = logging.getLogger(__name__)

#: Largest number of unknowns (K columns plus 3 per eliminated device) handled densely.
MAX_UNKNOWNS = 600
#: Largest dense Jacobian (observations x unknowns, floats) built on the way.
MAX_JACOBIAN_FLOATS = 8_000_000
#: Leverage cap in the HC3 correction (a row with h -> 1 fixes its own residual to 0).
_MAX_LEVERAGE = 0.95


def sandwich(model: nls.Model, lin: cov.Linearised, c: cov.Covariance,
             active: np.ndarray, weight: np.ndarray | None = None) -> cov.Covariance | None:
    """The covariance pieces of ``c`` widened by the sandwich (see module docstring), or
    None when the problem is too large for the dense form. Leverages are kept.

    ``weight`` (n_obs,): the IRLS weights of a robust (M-) estimate, whose ``c`` is then
    the inverse of the weighted normal equations N_w = J' W J; the sandwich is
    N_w^-1 J' diag((w s / (1 - w h))^2) J N_w^-1 (a down-weighted link counts by its
    bounded influence, not by its whole residual)."""
    p = lin.dk + 3 * lin.ne
    if p > MAX_UNKNOWNS or p * lin.s.size > MAX_JACOBIAN_FLOATS or p == 0:
        return None
    jac = cov._dense_jacobian(lin)                  # whitened, K columns then E blocks
    act = np.asarray(active, dtype=bool)
    npair = model.n_pairs
    w = np.ones(lin.s.size) if weight is None else np.asarray(weight, dtype=float)
    w = np.where(act, w, 0.0)
    h = np.clip(w * c.leverage, 0.0, _MAX_LEVERAGE)
    d = w.copy()
    rng = act.copy()
    rng[npair:] = False
    d[rng] = (w[rng] * lin.s[rng] / (1.0 - h[rng])) ** 2
    sj = sp.csr_matrix(jac)
    n = (sj.T @ sp.diags(w) @ sj).toarray()
    meat = (sj.T @ sp.diags(d) @ sj).toarray()
    try:
        n_inv = np.linalg.inv(n)
    except np.linalg.LinAlgError:
        return None
    n_inv = (n_inv + n_inv.T) / 2
    c_s = n_inv @ meat @ n_inv
    diff = (c_s - n_inv + (c_s - n_inv).T) / 2
    val, vec = np.linalg.eigh(diff)
    full = n_inv + (vec * np.clip(val, 0.0, None)) @ vec.T
    dk = lin.dk
    e = full[dk:, dk:].reshape(lin.ne, 3, lin.ne, 3)
    cov_e = np.einsum("tatb->tab", e) if lin.ne else np.zeros((0, 3, 3))
    return cov.Covariance(cov_kk=full[:dk, :dk], cov_e=cov_e, leverage=c.leverage)


#: Cauchy scale (in link sigmas) of the final pass over the long residuals of the inliers.
LONG_CAUCHY_SCALE = 0.75
#: Share of the links rejected as too long above which a site counts as NLOS-heavy.
NLOS_HEAVY_SHARE = 0.1


def downweight_long(model: nls.Model, done: outliers.Cleaned,
                    should_stop=None) -> outliers.Cleaned:
    """On an NLOS-heavy site (at least NLOS_HEAVY_SHARE of the links rejected as too long) the
    inliers still hold links with small excesses that no test can single out (+0.1..0.3 m,
    within a few link sigmas); they pull the devices by their excess. Refit the inliers with
    a one-sided Cauchy loss of scale LONG_CAUCHY_SCALE link sigmas on the long residuals (a
    redescending loss lets such links go; short ones stay quadratic). Other sites keep the
    least-squares fit."""
    npair = model.n_pairs
    use = done.active[:npair]
    if use.sum() < 3:
        return done
    long_out = (~use) & (done.lin.s[:npair] > 0)
    if long_out.sum() < NLOS_HEAVY_SHARE * npair:
        return done
    fit = nls.solve(model, done.fit.x, done.fit.offset_m, active=done.active, loss="cauchy",
                    f_scale=LONG_CAUCHY_SCALE, nlos=True, should_stop=should_stop)
    lin = nls.linearise(model, fit.x, fit.offset_m)
    act = done.active
    weight = long_weights(lin.s, npair) * act
    c = cov.covariance(cov.build(lin, weight))
    w = outliers.normalised(lin.s, c.leverage, act)
    return outliers.Cleaned(fit=fit, active=act, lin=lin, cov=c, w=w, blocked=done.blocked,
                            rounds=done.rounds, weight=weight)


def long_weights(s: np.ndarray, npair: int) -> np.ndarray:
    """IRLS weights of the one-sided Cauchy loss of :func:`downweight_long` (whitened
    residuals ``s``; survey rows and short ranges 1)."""
    w = np.ones(s.size)
    long_ = np.zeros(s.size, dtype=bool)
    long_[:npair] = s[:npair] > 0
    w[long_] = 1.0 / (1.0 + (s[long_] / LONG_CAUCHY_SCALE) ** 2)
    return w
