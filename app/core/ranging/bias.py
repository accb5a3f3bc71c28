"""RSSI-dependent range bias (paper Section II-B, eq. 8): fit, defaults and correction.

bias(rssi) = a1 tanh(a2 (rssi + a3)) + a4   [m], measured minus true range.

a1..a3 (the shape) are shared by devices of one UWB configuration and shipped as defaults
(:mod:`app.core.ranging.defaults`); a4 is a global shift that the hardware-delay calibration
absorbs, so a device-level correction uses the shape and the delays, not a4.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Callable

import numpy as np

from app.core.ranging.defaults import BiasCoefficients, default_bias
from app.errors import InputError

log = logging.getLogger(__name__)

LOSSES = ("soft_l1", "huber", "cauchy", "arctan", "linear")

#: Bounds of a1 [m], a2 [1/dB], a3 [dB], a4 [m]: a2 > 0 removes the (a1, a2) -> (-a1, -a2)
#: mirror solution; a3 keeps the tanh's centre at a level a DW1000 can report.
LOWER = np.array([-2.0, 1e-3, 30.0, -3.0])
UPPER = np.array([2.0, 1.0, 130.0, 3.0])

#: Fewer dB of RSSI spread than this cannot separate the tanh's shape from its offset.
MIN_SPAN_DB = 3.0


def bias_m(rssi_dbm, c: BiasCoefficients) -> np.ndarray:
    """Eq. 8: the range bias [m] at ``rssi_dbm``."""
    return shape_m(rssi_dbm, c) + c.a4


def shape_m(rssi_dbm, c: BiasCoefficients) -> np.ndarray:
    """a1 tanh(a2 (rssi + a3)) [m]: eq. 8 without the shift a4."""
    return c.a1 * np.tanh(c.a2 * (np.asarray(rssi_dbm, dtype=float) + c.a3))


def correct_ranges(measured_m, rssi_dbm, c: BiasCoefficients, *, include_a4: bool = True) -> np.ndarray:
    """Measured ranges with the bias removed: measured - bias(rssi) [m].

    ``include_a4=False`` removes only the shape, for ranges whose hardware-delay correction
    already carries the global shift.
    """
    b = bias_m(rssi_dbm, c) if include_a4 else shape_m(rssi_dbm, c)
    return np.asarray(measured_m, dtype=float) - b


@dataclass(frozen=True)
class BiasFit:
    """Result of fitting eq. 8.

    coefficients: a1..a4; std: their standard deviations (same order, from the Jacobian at
    the solution, scaled by the residual variance); covariance (4, 4); residuals_m (n,)
    measured - true - bias; rms_m: root mean square of the residuals; n: samples; success,
    message: solver outcome.
    """

    coefficients: BiasCoefficients
    std: tuple[float, float, float, float]
    covariance: np.ndarray
    residuals_m: np.ndarray
    rms_m: float
    n: int
    success: bool
    message: str

    def as_dict(self) -> dict:
        """The rss-fit JSON document."""
        c = self.coefficients
        return {"a1": c.a1, "a2": c.a2, "a3": c.a3, "a4": c.a4, "rms_m": self.rms_m, "n": self.n,
                "std": dict(zip(("a1", "a2", "a3", "a4"), self.std)),
                "success": self.success, "message": self.message}


def _model(p: np.ndarray, r: np.ndarray) -> np.ndarray:
    return p[0] * np.tanh(p[1] * (r + p[2])) + p[3]


def _jac(p: np.ndarray, r: np.ndarray) -> np.ndarray:
    x = p[1] * (r + p[2])
    th = np.tanh(x)
    sech2 = 1.0 - th**2
    return np.column_stack([th, p[0] * sech2 * (r + p[2]), p[0] * sech2 * p[1], np.ones_like(r)])


def fit_bias(
    rssi_dbm,
    error_m,
    *,
    start: BiasCoefficients | None = None,
    channel: int = 5,
    prf_mhz: int = 64,
    fix_shape: bool = False,
    loss: str = "soft_l1",
    f_scale_m: float = 0.05,
    progress: Callable[[float], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> BiasFit:
    """Fit a1..a4 of eq. 8 to range errors (measured - true) against RSSI.

    Parameters
    ----------
    rssi_dbm, error_m : (n,) samples [dBm], [m].
    start : starting shape; default the shipped coefficients of (channel, prf_mhz).
    fix_shape : keep a1..a3 of ``start`` and fit only a4 (robust location of the residual).
    loss, f_scale_m : robust loss of scipy's least_squares and its scale [m].
    progress, should_stop : called between the starting points tried.

    Raises InputError for fewer than 5 samples, non-finite values or an RSSI span too
    narrow to determine the shape.
    """
    from scipy.optimize import least_squares  # imported here: it costs every uwbc start 0.6 s

    r = np.asarray(rssi_dbm, dtype=float)
    e = np.asarray(error_m, dtype=float)
    if r.shape != e.shape or r.ndim != 1:
        raise InputError("RSSI and range errors must be two lists of the same length")
    if not (np.all(np.isfinite(r)) and np.all(np.isfinite(e))):
        raise InputError("RSSI and range errors must be finite numbers")
    if loss not in LOSSES:
        raise InputError(f"loss must be one of {', '.join(LOSSES)}, not {loss!r}")
    if start is None:
        start = default_bias(channel, prf_mhz)
    need = 1 if fix_shape else 5
    if len(r) < need:
        raise InputError(f"{len(r)} samples: at least {need} needed to fit the bias model")
    shape0 = np.array([start.a1, start.a2, start.a3])
    if fix_shape:
        return _fit_offset(r, e, start)
    span = float(r.max() - r.min())
    if span < MIN_SPAN_DB:
        raise InputError(
            f"the samples' RSSI spans only {span:.1f} dB ({r.min():.1f} to {r.max():.1f} dBm): "
            f"at least {MIN_SPAN_DB:g} dB is needed to fit the tanh shape; record at more "
            "distances or TX powers, or fit the offset only (--fix-shape)")
    a4_0 = float(np.median(e - shape0[0] * np.tanh(shape0[1] * (r + shape0[2]))))
    starts = [np.r_[shape0, a4_0]]
    # A second and third start centre the tanh inside the data, in case the shipped centre
    # lies outside the measured range (then its slope there is nearly flat).
    for centre in (-float(np.median(r)), -float(np.mean([r.min(), r.max()]))):
        p = np.r_[shape0[0], shape0[1], centre, 0.0]
        p[3] = float(np.median(e - p[0] * np.tanh(p[1] * (r + p[2]))))
        starts.append(p)
    best = None
    for k, p0 in enumerate(starts):
        if should_stop is not None and should_stop():
            break
        p0 = np.clip(p0, LOWER + 1e-9, UPPER - 1e-9)
        sol = least_squares(lambda p: _model(p, r) - e, p0, jac=lambda p: _jac(p, r),
                            bounds=(LOWER, UPPER), loss=loss, f_scale=f_scale_m, x_scale="jac")
        if best is None or sol.cost < best.cost:
            best = sol
        if progress is not None:
            progress((k + 1) / len(starts))
    if best is None:
        raise InputError("the bias fit was stopped before it started")
    p = best.x
    resid = e - _model(p, r)
    n = len(r)
    dof = max(n - 4, 1)
    jac = _jac(p, r)
    try:
        cov = np.linalg.inv(jac.T @ jac) * float(resid @ resid) / dof
    except np.linalg.LinAlgError:
        cov = np.full((4, 4), np.nan)
    std = tuple(float(np.sqrt(v)) if v >= 0 else float("nan") for v in np.diag(cov))
    at_bound = np.isclose(p, LOWER) | np.isclose(p, UPPER)
    msg = best.message
    if at_bound.any():
        names = ", ".join(n_ for n_, b in zip(("a1", "a2", "a3", "a4"), at_bound) if b)
        msg = f"{msg}; {names} at its bound (the data do not determine it well)"
        log.warning("bias fit: %s at its bound", names)
    coeffs = BiasCoefficients(*(float(v) for v in p))
    return BiasFit(coeffs, std, cov, resid, float(np.sqrt(np.mean(resid**2))), n,
                   bool(best.success), msg)


def _fit_offset(r: np.ndarray, e: np.ndarray, start: BiasCoefficients) -> BiasFit:
    """a4 alone: the median of (error - shape), its standard deviation from the MAD."""
    rest = e - start.a1 * np.tanh(start.a2 * (r + start.a3))
    a4 = float(np.median(rest))
    resid = rest - a4
    n = len(r)
    scatter = 1.4826 * float(np.median(np.abs(resid))) if n > 1 else float("nan")
    # the median's standard deviation is sqrt(pi/2) that of the mean
    std_a4 = scatter * np.sqrt(np.pi / 2 / n) if n > 1 else float("nan")
    cov = np.zeros((4, 4))
    cov[3, 3] = std_a4**2
    coeffs = BiasCoefficients(start.a1, start.a2, start.a3, a4)
    return BiasFit(coeffs, (0.0, 0.0, 0.0, float(std_a4)), cov, resid,
                   float(np.sqrt(np.mean(resid**2))), n, True, "shape fixed; a4 fitted")
