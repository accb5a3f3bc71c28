"""The result of the topology pipeline (:class:`TopologyResult`, :class:`Outlier`), and how
the final fit is turned into one."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from app.core.topology import nls
from app.core.topology.checks import Prepared


@dataclass(frozen=True)
class Outlier:
    """A rejected observation: a range pair (``coord`` None) or a surveyed coordinate."""

    from_id: str
    to_id: str
    range_m: float
    residual_m: float
    normalised: float
    rows: int = 1
    coord: str | None = None


@dataclass(frozen=True, eq=False)
class TopologyResult:
    """Result of :func:`solve_topology`.

    ids, roles (``"anchor"``/``"tag"``), surveyed : per located device.
    positions_m : (n, 3) [m]. marginals_m2 : (n, 3, 3) per-device covariance [m^2].
    anchor_ids, anchor_cov_m2 : joint covariance (3 na, 3 na) [m^2] of the anchors (x, y, z
        of each anchor in ``anchor_ids`` order), the Cov[a^ - a] of eq. 17 and 18.
    outliers : rejected observations. sigma_uwb_m, sigma_estimated : the sigma of one
    range row, sqrt(row_sigma_m^2 + link_sigma_m^2) (row scatter and link-to-link part).
    range_offset_m : common range offset (0 unless estimated), range_offset_std_m.
    chi2, dof : final cost and redundancy. relative : True without a survey (frame fixed
    by three anchors). frame : how the frame is defined. per_device : residual statistics.
    """

    ids: tuple[str, ...]
    roles: tuple[str, ...]
    surveyed: tuple[bool, ...]
    positions_m: np.ndarray
    marginals_m2: np.ndarray
    anchor_ids: tuple[str, ...]
    anchor_cov_m2: np.ndarray
    outliers: tuple[Outlier, ...]
    sigma_uwb_m: float
    sigma_estimated: bool
    warnings: tuple[str, ...]
    relative: bool
    frame: str
    success: bool
    message: str
    chi2: float = float("nan")
    dof: int = 0
    iterations: int = 0
    rounds: int = 0
    range_offset_m: float = 0.0
    range_offset_std_m: float = 0.0
    mirror_delta_chi2: float = float("nan")
    link_sigma_m: float = float("nan")
    row_sigma_m: float = float("nan")
    max_range_m: float = float("nan")
    unlocated: tuple[str, ...] = ()
    per_device: dict = field(default_factory=dict)
    options: dict = field(default_factory=dict)
    device_offsets: object = None   # app.core.topology.offsets.OffsetEstimate when estimated

    def position(self, device_id: str) -> np.ndarray:
        return self.positions_m[self.ids.index(device_id)]

    def marginal(self, device_id: str) -> np.ndarray:
        return self.marginals_m2[self.ids.index(device_id)]

    @property
    def is_anchor(self) -> np.ndarray:
        return np.array([r == "anchor" for r in self.roles], dtype=bool)


def marginals(model: nls.Model, done) -> np.ndarray:
    """Per-device 3 x 3 covariance (n, 3, 3) of a cleaned fit."""
    return _marginals(model, done)[0]


def _marginals(model: nls.Model, done) -> tuple[np.ndarray, np.ndarray]:
    """Per-device 3 x 3 covariance (n, 3, 3) and the dense K covariance padded with a zero
    row/column for held-fixed coordinates."""
    lay = model.layout()
    c = done.cov
    dk = lay["dk"]
    pad = np.zeros((dk + 1, dk + 1))
    pad[:dk, :dk] = c.cov_kk
    kcol = np.where(lay["kcol"] >= 0, lay["kcol"], dk)
    out = pad[kcol[:, :, None], kcol[:, None, :]]
    e = lay["eblk"] >= 0
    out[e] = c.cov_e[lay["eblk"][e]]
    return out, pad


def assemble(prep: Prepared, model: nls.Model, done, sigma: float, estimated: bool,
             warnings: list[str], frame: str, relative: bool, opts, mirror_delta: float):
    """Build the result object (marginals, joint anchor covariance, outliers, statistics)."""
    fit = done.fit
    lay = model.layout()
    marg, pad = _marginals(model, done)
    dk = lay["dk"]
    anchors = np.flatnonzero(~prep.is_tag)
    kcol = np.where(lay["kcol"] >= 0, lay["kcol"], dk)
    acol = kcol[anchors].reshape(-1)
    anchor_cov = pad[acol[:, None], acol[None, :]]
    off_std = float(np.sqrt(pad[lay["off"], lay["off"]])) if lay["off"] >= 0 else 0.0
    npair = model.n_pairs
    first_row = np.zeros(prep.pairs.size, dtype=np.int64)
    first_row[prep.pairs.row_pair[::-1]] = np.arange(prep.pairs.row_pair.size)[::-1]
    ids = prep.ids
    data = prep.data
    e_m = done.lin.s[:npair] * model.pair_sigma_m
    found = []
    for k in np.flatnonzero(~done.active[:npair]):
        r = first_row[k]
        found.append(Outlier(from_id=ids[data.from_index[r]], to_id=ids[data.to_index[r]],
                             range_m=float(model.pair_r_m[k]), residual_m=float(e_m[k]),
                             normalised=float(done.w[k]), rows=int(prep.pairs.count[k])))
    found.sort(key=lambda o: -abs(o.normalised))
    sv_res = done.lin.s[npair:] * model.sv_sigma_m
    for k in np.flatnonzero(~done.active[npair:]):
        dev, c = int(model.sv_dev[k]), int(model.sv_coord[k])
        axis = "xyz"[c]
        row = prep.survey.where(int(prep.sv_row[k])) if prep.survey is not None else "survey"
        warnings.append(f"probable typo in {row} ({ids[dev]}): surveyed {axis} = "
                        f"{model.sv_value_m[k]:.3f} m, but the ranges put it at "
                        f"{fit.x[dev, c]:.3f} m ({abs(sv_res[k]):.2f} m, "
                        f"{abs(done.w[npair + k]):.0f} sigma); that coordinate was left out")
        found.append(Outlier(from_id=ids[dev], to_id="survey", range_m=float(model.sv_value_m[k]),
                             residual_m=float(-sv_res[k]), normalised=float(done.w[npair + k]),
                             coord=axis))
    act = done.active
    n_act = np.bincount(np.r_[model.pair_p[act[:npair]], model.pair_q[act[:npair]]],
                        minlength=prep.n)
    by_device: dict[int, list[int]] = {}
    for k in np.flatnonzero(done.blocked & act):
        if abs(done.w[k]) <= opts.reject_sigma:
            continue
        if k < npair:
            ends = (int(model.pair_p[k]), int(model.pair_q[k]))
            weak = [d for d in ends if n_act[d] <= opts.min_ranges]
            if weak:                  # blocked because it is needed, not only protected
                by_device.setdefault(weak[0], []).append(int(k))
        else:
            j = k - npair
            dev = int(model.sv_dev[j])
            warnings.append(f"{ids[dev]}: surveyed {'xyz'[int(model.sv_coord[j])]} disagrees "
                            f"with the ranges by {abs(sv_res[j]):.2f} m "
                            f"({abs(done.w[k]):.1f} sigma); check the survey")
    for dev, ks in by_device.items():
        k = max(ks, key=lambda q: abs(done.w[q]))
        r = first_row[k]
        a, b = ids[data.from_index[r]], ids[data.to_index[r]]
        more = f" and {len(ks) - 1} more" if len(ks) > 1 else ""
        warnings.append(f"{ids[dev]}: range {a}-{b} (residual {e_m[k]:+.2f} m, "
                        f"{abs(done.w[k]):.1f} sigma){more} looks like an outlier but is needed "
                        f"to locate {ids[dev]}, which has only {int(n_act[dev])} ranges: its "
                        f"position is unreliable; record more ranges to {ids[dev]}")
    counts = np.bincount(np.r_[model.pair_p[act[:npair]], model.pair_q[act[:npair]]],
                         minlength=prep.n)
    rejected = np.bincount(np.r_[model.pair_p[~act[:npair]], model.pair_q[~act[:npair]]],
                           minlength=prep.n)
    s2 = np.where(act[:npair], done.w[:npair] ** 2, 0.0)
    ss = np.bincount(np.r_[model.pair_p, model.pair_q], weights=np.r_[s2, s2], minlength=prep.n)
    per_device = {
        ids[k]: {"ranges": int(counts[k]), "rejected": int(rejected[k]),
                 "rms_normalised_residual": float(np.sqrt(ss[k] / counts[k])) if counts[k] else None}
        for k in range(prep.n)}
    n_par = dk + 3 * lay["ne"]
    return TopologyResult(
        ids=ids, roles=tuple("tag" if t else "anchor" for t in prep.is_tag),
        surveyed=tuple(bool(s) for s in prep.surveyed), positions_m=fit.x.copy(),
        marginals_m2=marg, anchor_ids=tuple(ids[k] for k in anchors), anchor_cov_m2=anchor_cov,
        outliers=tuple(found), sigma_uwb_m=float(np.hypot(prep.links.row_sigma_m, sigma)),
        sigma_estimated=estimated, link_sigma_m=float(sigma),
        row_sigma_m=float(prep.links.row_sigma_m),
        warnings=tuple(warnings), relative=relative, frame=frame, success=bool(fit.converged),
        message=fit.message, chi2=float(np.sum(done.lin.s[act] ** 2)),
        dof=int(act.sum()) - n_par, iterations=fit.iterations, rounds=done.rounds,
        range_offset_m=float(fit.offset_m), range_offset_std_m=off_std,
        max_range_m=prep.max_range_m, unlocated=prep.unlocated, per_device=per_device,
        mirror_delta_chi2=mirror_delta, options=opts.to_dict())
