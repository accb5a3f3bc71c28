"""The physical model of the simulated site: clocks, link budget, bias, noise, loss.

Every number here is documented in docs/simulator.md; the tests check the recorded data
against these formulas and the site's declared values.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass

from app.core.ranging.constants import RX_LEVEL_A_DB, SPEED_OF_LIGHT_AIR_M_S, TICK_S
from app.core.ranging.defaults import BiasCoefficients, default_bias
from app.core.site.layout import UwbConfig

C_M_S = SPEED_OF_LIGHT_AIR_M_S

#: Clock drift: eps(t) = ppm + DRIFT_PPM sin(2 pi t / DRIFT_PERIOD_S + phase) [ppm].
DRIFT_PPM = 0.02
DRIFT_PERIOD_S = 300.0

#: RX level at 1 m with TX gain 15 dB [dBm]; free-space slope 20 dB per decade.
RSSI_AT_1M_DBM = -58.0
REFERENCE_TX_POWER_DB = 15.0
#: NLOS attenuation: base plus per metre of excess path [dB], capped.
NLOS_BASE_DB = 3.0
NLOS_PER_M_DB = 4.0
NLOS_MAX_DB = 15.0
#: Range noise grows as sigma = range_noise_m sqrt(1 + 10^((NOISE_KNEE_DBM - rssi) / 10)).
NOISE_KNEE_DBM = -90.0
#: Packet loss: base + logistic around the sensitivity [dBm] with the given width [dB].
BASE_LOSS = 0.002
SENSITIVITY_DBM = -101.0
SENSITIVITY_WIDTH_DB = 1.0
#: Scatter of the RSSI the device estimates from its registers around the true level [dB].
RSSI_JITTER_DB = 0.15


def sfd_correction(data_rate_kbps: int) -> int:
    """Symbols to subtract from RXPACC for N (DW1000 manual 4.7.2, standard SFD)."""
    return 64 if data_rate_kbps == 110 else 5


def rx_level_dbm(cir_power: int, rx_pacc: int, prf_mhz: int, data_rate_kbps: int) -> float:
    """RX level = 10 log10(C 2^17 / N^2) - A (DW1000 manual 4.7.2)."""
    n = max(1, rx_pacc - sfd_correction(data_rate_kbps))
    return 10.0 * math.log10(max(cir_power, 1) * 131072.0 / (n * n)) - RX_LEVEL_A_DB[prf_mhz]


def fp_level_dbm(f1: int, f2: int, f3: int, rx_pacc: int, prf_mhz: int, data_rate_kbps: int) -> float:
    """First-path level = 10 log10((F1^2 + F2^2 + F3^2) / N^2) - A (DW1000 manual 4.7.1)."""
    n = max(1, rx_pacc - sfd_correction(data_rate_kbps))
    return 10.0 * math.log10(max(f1 * f1 + f2 * f2 + f3 * f3, 1) / (n * n)) - RX_LEVEL_A_DB[prf_mhz]


class Clock:
    """t_dev = (1 + ppm 1e-6 + drift(t)) t_true + offset, in ticks (unwrapped, float).

    The drift term is integrated: its contribution to the time reading is
    -(d / w) (cos(w t + phase) - cos(phase)) with d = DRIFT_PPM 1e-6, w = 2 pi / period.
    """

    __slots__ = ("ppm", "offset_ticks", "phase", "_w", "_d")

    def __init__(self, ppm: float, offset_ticks: float, phase: float) -> None:
        self.ppm = ppm
        self.offset_ticks = offset_ticks
        self.phase = phase
        self._w = 2.0 * math.pi / DRIFT_PERIOD_S
        self._d = DRIFT_PPM * 1e-6

    def rate(self, t: float) -> float:
        """d t_dev / d t_true at true time t."""
        return 1.0 + self.ppm * 1e-6 + self._d * math.sin(self._w * t + self.phase)

    def ticks(self, t: float) -> float:
        """Device time [ticks, unwrapped] at true time t [s]."""
        drift = -(self._d / self._w) * (math.cos(self._w * t + self.phase) - math.cos(self.phase))
        return self.offset_ticks + (t * (1.0 + self.ppm * 1e-6) + drift) / TICK_S

    def true_time(self, ticks: float, t_guess: float) -> float:
        """True time at which the device reads ``ticks``, near t_guess (one Newton step)."""
        return t_guess + (ticks - self.ticks(t_guess)) * TICK_S / self.rate(t_guess)

    def jump(self, ticks: float) -> None:
        """A discontinuity of the time reading (a fault, e.g. a counter glitch)."""
        self.offset_ticks += ticks


@dataclass(frozen=True)
class LinkBudget:
    """What a reception on one link looks like: levels [dBm], bias and noise [m], loss [0-1]."""

    distance_m: float
    path_m: float
    rssi_dbm: float
    fp_dbm: float
    bias_m: float
    sigma_m: float
    p_loss: float


class RadioModel:
    """Link budget, RSSI bias (paper eq. 8 with the shipped defaults), noise and loss."""

    def __init__(self, config: UwbConfig, range_noise_m: float) -> None:
        self.config = config
        self.range_noise_m = range_noise_m
        self.bias: BiasCoefficients = default_bias(config.channel, config.prf_mhz)

    def bias_m(self, rssi_dbm: float) -> float:
        """Range bias at an RX level: a1 tanh(a2 (rssi + a3)) + a4 [m]."""
        b = self.bias
        return b.a1 * math.tanh(b.a2 * (rssi_dbm + b.a3)) + b.a4

    def sigma_m(self, rssi_dbm: float) -> float:
        """Standard deviation of a DS-TWR range at an RX level [m]."""
        return self.range_noise_m * math.sqrt(1.0 + 10.0 ** ((NOISE_KNEE_DBM - rssi_dbm) / 10.0))

    def budget(self, distance_m: float, extra_m: float, tx_power_db: float) -> LinkBudget:
        """The link budget of a link of true length ``distance_m`` with NLOS excess ``extra_m``."""
        path = distance_m + extra_m
        rssi = RSSI_AT_1M_DBM + (tx_power_db - REFERENCE_TX_POWER_DB) - 20.0 * math.log10(max(path, 0.3))
        fp_gap = 1.5
        if extra_m > 0:
            att = min(NLOS_MAX_DB, NLOS_BASE_DB + NLOS_PER_M_DB * extra_m)
            rssi -= att
            fp_gap += att  # the direct path is what the obstacle weakens most
        p = BASE_LOSS + 1.0 / (1.0 + math.exp((rssi - SENSITIVITY_DBM) / SENSITIVITY_WIDTH_DB))
        return LinkBudget(distance_m, path, rssi, rssi - fp_gap, self.bias_m(rssi), self.sigma_m(rssi),
                          min(1.0, p))

    def levels(self, rssi_dbm: float, fp_dbm: float, rng: random.Random) -> tuple[float, float]:
        """The levels a device reports (0.01 dB steps, the jitter of :meth:`diagnostics`),
        without the registers: what a device without a host puts in its Final."""
        j = rng.gauss(0.0, RSSI_JITTER_DB)
        return round(rssi_dbm + j, 2), round(fp_dbm + j, 2)

    def diagnostics(self, rssi_dbm: float, fp_dbm: float, rng: random.Random
                    ) -> tuple[float, float, int, int, int, int, int, int]:
        """Registers that reproduce the levels through the manual's formulas.

        Returns (rssi_dbm, fp_dbm, C, F1, F2, F3, RXPACC, std_noise), the levels recomputed
        from the integer registers (so they agree with them exactly).
        """
        cfg = self.config
        a = RX_LEVEL_A_DB[cfg.prf_mhz]
        rx_pacc = cfg.preamble + sfd_correction(cfg.data_rate_kbps) - rng.randrange(4)
        n = rx_pacc - sfd_correction(cfg.data_rate_kbps)
        level = rssi_dbm + rng.gauss(0.0, RSSI_JITTER_DB)
        cir = max(1, min(0xFFFFFFFF, int(round(10.0 ** ((level + a) / 10.0) * n * n / 131072.0))))
        fp_total = 10.0 ** ((fp_dbm + a) / 10.0) * n * n
        shares = [w * (1.0 + 0.05 * rng.gauss(0.0, 1.0)) for w in (0.36, 0.34, 0.30)]
        total = sum(shares)
        f = [max(1, min(0xFFFF, int(round(math.sqrt(fp_total * s / total))))) for s in shares]
        noise = int(max(1, min(0xFFFF, round(rng.gauss(60.0, 5.0)))))
        return (rx_level_dbm(cir, rx_pacc, cfg.prf_mhz, cfg.data_rate_kbps),
                fp_level_dbm(f[0], f[1], f[2], rx_pacc, cfg.prf_mhz, cfg.data_rate_kbps),
                cir, f[0], f[1], f[2], rx_pacc, noise)


def tof_s(path_m: float) -> float:
    """Time of flight over a path [s]."""
    return path_m / C_M_S
