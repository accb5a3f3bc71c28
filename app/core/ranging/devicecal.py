"""Device calibration from one campaign of pairs at laser distances (paper Section II).

The RSSI bias shape (eq. 8) and the hardware delays (eq. 9-12) are estimated together by
alternation: delays with the current shape removed, then the shape refitted to what the
delays leave, and again. The delays absorb eq. 8's global shift a4, so a corrected range is

    measured - a1 tanh(a2 (rssi + a3)) - c (X_a + X_b) / 2.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from typing import Callable, Mapping, Sequence

import numpy as np

from app.core.ranging.bias import BiasFit, fit_bias, shape_m
from app.core.ranging.constants import SPEED_OF_LIGHT_AIR_M_S
from app.core.ranging.defaults import BiasCoefficients, default_bias
from app.core.ranging.hwdelay import DelayResult, estimate_delays

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DeviceCalibration:
    """Bias shape (a4 = 0: carried by the delays) and per-device delays X [ns]."""

    shape: BiasCoefficients
    delays_ns: dict
    bias_fit: BiasFit
    delay_result: DelayResult

    def correct(self, measured_m, rssi_dbm, a: Sequence[str], b: Sequence[str],
                speed_of_light: float = SPEED_OF_LIGHT_AIR_M_S) -> np.ndarray:
        """Calibrated ranges [m] of (n,) measurements between devices a[i] and b[i]."""
        xa = np.array([self.delays_ns[str(d)] for d in a], dtype=float)
        xb = np.array([self.delays_ns[str(d)] for d in b], dtype=float)
        return (np.asarray(measured_m, dtype=float) - shape_m(rssi_dbm, self.shape)
                - speed_of_light * 0.5 * (xa + xb) * 1e-9)


def pair_delay_m(a: Sequence[str], b: Sequence[str], delays_ns: Mapping[str, float],
                 speed_of_light: float = SPEED_OF_LIGHT_AIR_M_S) -> np.ndarray:
    """c (X_a + X_b) / 2 [m] for each pair (eq. 11)."""
    xa = np.array([delays_ns[str(d)] for d in a], dtype=float)
    xb = np.array([delays_ns[str(d)] for d in b], dtype=float)
    return speed_of_light * 0.5 * (xa + xb) * 1e-9


def calibrate_devices(
    a: Sequence[str],
    b: Sequence[str],
    measured_m,
    true_m,
    rssi_dbm,
    *,
    channel: int = 5,
    prf_mhz: int = 64,
    references: Mapping[str, float] | None = None,
    iterations: int = 3,
    speed_of_light: float = SPEED_OF_LIGHT_AIR_M_S,
    progress: Callable[[float], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> DeviceCalibration:
    """Bias shape and hardware delays from DS-TWR pairs at laser distances.

    Parameters
    ----------
    a, b : (n,) device ids; measured_m, true_m : (n,) [m]; rssi_dbm : (n,) RX level.
    channel, prf_mhz : configuration of the starting shape.
    references : devices of known delay [ns].
    iterations : rounds of (delays, shape) alternation after the first delay estimate.

    The pairs should span the RSSI range the site will see (several distances per pair);
    the shape is then determined by the within-pair variation and the delays by the
    across-pair one.
    """
    meas = np.asarray(measured_m, dtype=float)
    true = np.asarray(true_m, dtype=float)
    rssi = np.asarray(rssi_dbm, dtype=float)
    shape = default_bias(channel, prf_mhz)
    kw = dict(rssi_dbm=rssi, references=references, speed_of_light=speed_of_light)
    delays = estimate_delays(a, b, meas, true, shape=shape, **kw)
    fit = None
    for k in range(max(1, iterations)):
        if should_stop is not None and should_stop():
            break
        dmap = {d.device: d.delay_ns for d in delays.delays}
        rest = meas - true - pair_delay_m(a, b, dmap, speed_of_light)
        fit = fit_bias(rssi, rest, start=shape)
        shape = replace(fit.coefficients, a4=0.0)
        delays = estimate_delays(a, b, meas, true, shape=shape, **kw)
        log.info("device calibration round %d: %s; %s", k + 1, fit.coefficients, delays.message)
        if progress is not None:
            progress((k + 1) / max(1, iterations))
    if fit is None:
        fit = fit_bias(rssi, meas - true, start=shape, fix_shape=True)
    return DeviceCalibration(shape, {d.device: d.delay_ns for d in delays.delays}, fit, delays)
