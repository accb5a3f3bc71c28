"""Per-device range offsets estimated with the positions (``uwbc solve --device-offsets``).

An uncalibrated device adds its own constant to every range it takes part in (antenna delay
not calibrated): ``r_ij = |x_i - x_j| + o_i + o_j``. A tag stop ``T1@3`` belongs to the
device ``T1`` (the part before ``@``), so all stops of one tag share one offset.

Procedure: the ordinary solve (:func:`app.core.topology.pipeline.solve_topology`) with one common
range offset decides the outliers; on its inlier links (one Hodges-Lehmann value per link) the positions and the
offsets are then estimated jointly by dense Gauss-Newton (survey rows with their sigma, the
link sigma of the solve); the ranges corrected by the estimated offsets are solved again for
the final positions and covariance (those are conditional on the offsets; the offsets' own
std comes from the joint fit). Not every offset is identifiable: on a graph of anchor-to-tag
ranges only, adding c to every anchor and -c to every tag changes no range. Such offsets
are named. The offsets are modelled as half a common link offset ``c`` (free) plus a
deviation per device with a prior std :data:`SPREAD_M` (boards scatter about their common
value), which fixes the unidentifiable directions; the link sums ``o_i + o_j`` and their
mean over the links are reported with their std.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from app.core.topology import links
from app.core.topology import heights as topology_heights
from app.core.ranging.constants import SPEED_OF_LIGHT_AIR_M_S
from app.core.topology.data import RangeData, Survey, canonical, pair_table
from app.errors import InputError

log = logging.getLogger(__name__)

#: Largest number of unknowns of the dense joint fit.
MAX_UNKNOWNS = 3000
#: Prior std [m] of a device's offset about the common value (half the common link offset):
#: uncalibrated DW1000 antenna delays scatter by about 0.1 m of range from board to board.
SPREAD_M = 0.10
#: An offset whose null-space component exceeds this is not identifiable.
NULL_TOL = 1e-3


@dataclass(frozen=True)
class DeviceOffset:
    """One device's range offset [m] and its std [m]; ``identifiable`` False when the data
    determine only sums of it with other devices' offsets (then the value is the
    smallest-norm choice)."""

    device_id: str
    offset_m: float
    std_m: float
    identifiable: bool
    links: int


@dataclass(frozen=True)
class OffsetEstimate:
    """Every device's offset, the mean link offset (mean of o_i + o_j over the inlier links)
    with its std, and the devices whose offset is not identifiable."""

    offsets: tuple[DeviceOffset, ...]
    mean_link_offset_m: float
    mean_link_offset_std_m: float
    not_identifiable: tuple[str, ...]
    spread_m: float = 0.10

    def as_dict(self) -> dict:
        return {
            "mean_link_offset_m": self.mean_link_offset_m,
            "mean_link_offset_std_m": self.mean_link_offset_std_m,
            "not_identifiable": list(self.not_identifiable),
            "spread_prior_m": self.spread_m,
            "devices": [{"id": o.device_id, "offset_m": o.offset_m, "std_m": o.std_m,
                         "identifiable": o.identifiable, "links": o.links}
                        for o in self.offsets],
        }


def device_of(device_id: str) -> str:
    """The physical device of an id: a tag stop ``T1@3`` is the device ``T1``."""
    return device_id.split("@", 1)[0]


def _joint(x0, pi, pj, r_m, sig_m, dev_p, dev_q, n_dev, sv_k, sv_c, sv_v, sv_s, free,
           spread_m: float, iterations: int = 300):
    """Dense Gauss-Newton on positions (free coordinates), the common link offset c and the
    devices' deviations d (range offset of a link: c + d_i + d_j; prior d ~ N(0, spread)).
    Returns positions, c, d, the covariance of (c, d), the null-space components of the
    deviations without the prior, and the fit's chi2 per degree of freedom."""
    n = x0.shape[0]
    col = np.full((n, 3), -1)
    col[free] = np.arange(int(free.sum()))
    nx = int(free.sum())
    npar = nx + 1 + n_dev
    if npar > MAX_UNKNOWNS:
        raise InputError(f"--device-offsets: {npar} unknowns, more than {MAX_UNKNOWNS}")
    x = x0.copy()
    th = np.zeros(1 + n_dev)           # c, then the deviations
    P = r_m.size
    rows_p = np.arange(P)
    n_sv = sv_k.size
    J = np.zeros((P + n_sv + n_dev, npar))
    prior_rows = P + n_sv + np.arange(n_dev)
    def resid(x, th):
        diff = x[pi] - x[pj]
        d = np.maximum(np.linalg.norm(diff, axis=1), 1e-9)
        dev = th[1:]
        s = np.concatenate([(r_m - d - th[0] - dev[dev_p] - dev[dev_q]) / sig_m,
                            (x[sv_k, sv_c] - sv_v) / sv_s, dev / spread_m])
        return s, diff, d

    s, diff, d = resid(x, th)
    cost = float(s @ s)
    lam = 1e-4
    for _ in range(iterations):
        J[:] = 0.0
        u = diff / (d * sig_m)[:, None]          # d s / d x_j; d s / d x_i = -u
        for c in range(3):
            ci, cj = col[pi, c], col[pj, c]
            m = ci >= 0
            np.add.at(J, (rows_p[m], ci[m]), -u[m, c])
            m = cj >= 0
            np.add.at(J, (rows_p[m], cj[m]), u[m, c])
        J[rows_p, nx] = -1.0 / sig_m
        np.add.at(J, (rows_p, nx + 1 + dev_p), -1.0 / sig_m)
        np.add.at(J, (rows_p, nx + 1 + dev_q), -1.0 / sig_m)
        cs = col[sv_k, sv_c]
        m = cs >= 0
        J[P + np.flatnonzero(m), cs[m]] = 1.0 / sv_s[m]
        J[prior_rows, nx + 1 + np.arange(n_dev)] = 1.0 / spread_m
        N = J.T @ J
        g = J.T @ s
        accepted = False
        for _ in range(10):    # Levenberg-Marquardt: damp until the cost decreases
            a = N + lam * np.diag(np.diag(N) + 1e-9)
            step = -np.linalg.lstsq(a, g, rcond=1e-12)[0]
            xn, thn = x.copy(), th + step[nx:]
            xn[free] += step[:nx][col[free]]
            sn, dn_diff, dn = resid(xn, thn)
            cn = float(sn @ sn)
            if cn <= cost:
                accepted = True
                break
            lam *= 10.0
        if not accepted:
            break
        small = np.max(np.abs(step)) < 1e-7 or cost - cn < 1e-10 * cost
        x, th, s, diff, d, cost = xn, thn, sn, dn_diff, dn, cn
        lam = max(lam / 10.0, 1e-9)
        if small:
            break
    covar = np.linalg.pinv(N, rcond=1e-12)
    # identifiability one by one: the data alone (no prior rows)
    J0 = J[:P + n_sv]
    w, v = np.linalg.eigh(J0.T @ J0)
    null = v[:, w <= max(float(w.max()), 1.0) * 1e-10]
    dof = max(P + n_sv - (npar - null.shape[1]), 1)
    chi2 = float(s[:P + n_sv] @ s[:P + n_sv])
    return x, th[0], th[1:], covar[nx:, nx:], null[nx:], chi2 / dof


def estimate(data: RangeData, survey: Survey | None, result, sigma_ga_m: float,
             spread_m: float = None) -> OffsetEstimate:
    """Per-device offsets on the inlier links of ``result`` (a TopologyResult of ``data``)
    with its positions as the start; the devices' deviations from the common value have the
    prior std ``spread_m`` (default :data:`SPREAD_M`)."""
    spread_m = SPREAD_M if spread_m is None else float(spread_m)
    ids = result.ids
    index = {d: k for k, d in enumerate(ids)}
    rejected = {frozenset((o.from_id, o.to_id)) for o in result.outliers if o.coord is None}
    pairs = pair_table(data)
    value, _, _ = links.link_values(data, pairs)
    pi, pj, keep = [], [], []
    for k in range(pairs.size):
        a, b = data.device_ids[pairs.i[k]], data.device_ids[pairs.j[k]]
        if a in index and b in index and frozenset((a, b)) not in rejected:
            pi.append(index[a]), pj.append(index[b]), keep.append(k)
    pi, pj, keep = np.array(pi), np.array(pj), np.array(keep)
    devices = sorted({device_of(d) for d in ids})
    dnum = {d: k for k, d in enumerate(devices)}
    dev = np.array([dnum[device_of(d)] for d in ids])
    b = result.link_sigma_m if np.isfinite(result.link_sigma_m) else result.sigma_uwb_m
    row = result.row_sigma_m if np.isfinite(result.row_sigma_m) else 0.0
    sig = np.maximum(np.sqrt(row ** 2 / pairs.count[keep] + b ** 2), links.MIN_SIGMA_M)
    free = np.ones((len(ids), 3), dtype=bool)
    if survey is not None:
        rows, axes = np.nonzero(np.isfinite(survey.xyz_m))
        known = np.array([survey.ids[r] in index for r in rows], dtype=bool)
        rows, axes = rows[known], axes[known]
        sv_k = np.array([index[survey.ids[r]] for r in rows], dtype=np.int64)
        sv_c, sv_v = axes, survey.xyz_m[rows, axes]
        sv_s = np.where(np.isnan(survey.std_m[rows]), sigma_ga_m, survey.std_m[rows])
    else:
        sv_k = sv_c = np.zeros(0, dtype=int)
        sv_v = sv_s = np.zeros(0)
        # no survey: the relative frame's gauge (first anchor fixed, second on x, third in xy)
        free[0, :] = False
        free[1, 1:] = False
        free[2, 2] = False
    x, c0, dv, c_th, null_d, vf = _joint(result.positions_m, pi, pj, value[keep], sig,
                                         dev[pi], dev[pj], len(devices), sv_k, sv_c, sv_v,
                                         sv_s, free, spread_m)
    log.debug("device offsets: chi2 per degree of freedom %.2f", vf)
    c_th = c_th * max(vf, 1.0)  # an inflated fit widens the stds, a good one does not shrink them
    nd = len(devices)
    # a device's offset: half the common link offset plus its deviation
    a = np.hstack([np.full((nd, 1), 0.5), np.eye(nd)])
    null_o = a @ null_d
    unident = (np.linalg.norm(null_o, axis=1) > NULL_TOL) if null_o.size else np.zeros(nd, bool)
    n_links = np.bincount(np.concatenate([dev[pi], dev[pj]]), minlength=nd)
    o = a @ np.concatenate([[c0], dv])
    std = np.sqrt(np.clip(np.einsum("ij,jk,ik->i", a, c_th, a), 0.0, None))
    offs = tuple(DeviceOffset(d, float(o[k]), float(std[k]), not bool(unident[k]),
                              int(n_links[k])) for k, d in enumerate(devices))
    g = np.zeros(nd + 1)
    g[0] = 1.0
    np.add.at(g[1:], dev[pi], 1.0 / pi.size)
    np.add.at(g[1:], dev[pj], 1.0 / pi.size)
    mean = float(g @ np.concatenate([[c0], dv]))
    return OffsetEstimate(offs, mean, float(np.sqrt(max(g @ c_th @ g, 0.0))),
                          tuple(d for k, d in enumerate(devices) if unident[k]), spread_m)


def corrected(data: RangeData, est: OffsetEstimate) -> RangeData:
    """``data`` with every row's range less the offsets of its two devices."""
    by = {o.device_id: o.offset_m for o in est.offsets}
    per = np.array([by.get(device_of(d), 0.0) for d in data.device_ids])
    return replace(data, range_m=data.range_m - per[data.from_index] - per[data.to_index])


@dataclass(frozen=True)
class DelayEstimate:
    """A device's hardware delay X = X_T + X_R [ns] (paper eq. 9-11) from its range offset."""

    device_id: str
    delay_ns: float
    std_ns: float


def offset_to_delay_ns(offset_m: float, speed_m_s: float = SPEED_OF_LIGHT_AIR_M_S) -> float:
    """The hardware delay [ns] of a device whose every range is ``offset_m`` long: a delay
    X lengthens a range by c X / 2 (eq. 11, half the pair's delays), so X = 2 o / c.
    The same scale converts a std."""
    return 2.0 * offset_m / speed_m_s * 1e9


def delay_estimates(est: OffsetEstimate, speed_m_s: float = SPEED_OF_LIGHT_AIR_M_S
                    ) -> tuple[DelayEstimate, ...]:
    """The hardware delays of the devices whose offset is identifiable one by one (the
    others lean on the spread prior and are left out), with their std."""
    return tuple(DelayEstimate(o.device_id, offset_to_delay_ns(o.offset_m, speed_m_s),
                               offset_to_delay_ns(o.std_m, speed_m_s))
                 for o in est.offsets if o.identifiable and np.isfinite(o.offset_m)
                 and np.isfinite(o.std_m))


def notes(est: OffsetEstimate) -> list[str]:
    """Lines for the result's warnings and the summary."""
    out = [f"device offsets estimated; mean link offset {est.mean_link_offset_m:+.3f} m "
           f"+- {est.mean_link_offset_std_m:.3f} m"]
    if est.not_identifiable:
        out.append("device offsets not identifiable one by one (only their sums on each link "
                   f"are; values lean on the {est.spread_m:.2f} m spread prior): "
                   + ", ".join(est.not_identifiable))
    return out


def solve(data: RangeData, survey: Survey | None, opts, progress=None, should_stop=None, *,
          solve_topology: Callable):
    """``solve_topology`` (:func:`app.core.topology.pipeline.solve_topology`, passed in by it, so that
    this module does not import the solver) with one range offset per device (see the module
    docstring); the result carries the :class:`OffsetEstimate` in ``device_offsets``."""
    base = replace(opts, device_offsets=False, range_offset=False)
    data = canonical(data)
    # the outliers are decided with one common offset, the model nearest to this one
    first = solve_topology(data, survey, replace(base, range_offset=True), None,
                                    should_stop)
    if not first.success:
        return first
    sv = survey
    if opts.tag_height_m is not None:
        sv = topology_heights.with_tag_heights(data, survey, opts.tag_height_m,
                                               opts.tag_height_std_m)
    est = estimate(data, sv, first, opts.sigma_ga_m)
    log.info("device offsets: %s", ", ".join(f"{o.device_id} {o.offset_m:+.3f}"
                                             for o in est.offsets))
    res = solve_topology(corrected(data, est), survey, base, progress, should_stop)
    return replace(res, device_offsets=est, warnings=tuple(res.warnings) + tuple(notes(est)),
                   options={**res.options, "device_offsets": True})
