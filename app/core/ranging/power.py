"""Received power from DW1000 diagnostics (user manual section 4.7) and the linear-regime check.

RX level = 10 log10(C 2^17 / N^2) - A, first-path level = 10 log10((F1^2 + F2^2 + F3^2) / N^2) - A
[dBm]; C the CIR power register, F1..F3 the first-path amplitudes, N the preamble
accumulation count (RXPACC), A = 113.77 dB at 16 MHz PRF and 121.74 dB at 64 MHz PRF.

The manual corrects N for the SFD when RXPACC equals RXPACC_NOSAT; many firmwares (the
Hanyang logger among them) report the level with the raw RXPACC, so the correction is an
explicit, separate step (:func:`corrected_pacc`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.core.ranging.constants import RX_LEVEL_A_DB
from app.errors import InputError

#: Paper II-B: bias vs RSSI is close to linear below these levels [dBm], by PRF [MHz].
LINEAR_REGIME_MAX_DBM: dict[int, float] = {64: -84.0, 16: -86.0}

#: DW1000 manual: subtracted from RXPACC when RXPACC == RXPACC_NOSAT, by (SFD, data rate kbps).
_SFD_PACC_ADJUST = {
    ("standard", 110): 64, ("standard", 850): 5, ("standard", 6800): 5,
    ("decawave", 110): 82, ("decawave", 850): 18, ("decawave", 6800): 10,
}

#: Decawave application note APS006: RX minus first-path level above this suggests NLOS [dB].
NLOS_LEVEL_GAP_DB = 10.0


def _a_db(prf_mhz: int) -> float:
    try:
        return RX_LEVEL_A_DB[int(prf_mhz)]
    except (KeyError, ValueError, TypeError):
        raise InputError(f"PRF {prf_mhz} MHz does not exist on the DW1000 (16 or 64)") from None


def corrected_pacc(rx_pacc, rx_pacc_nosat=None, *, data_rate_kbps: int = 6800,
                   sfd: str = "standard") -> np.ndarray:
    """RXPACC corrected for the SFD as the DW1000 manual says.

    Where ``rx_pacc == rx_pacc_nosat`` (or everywhere when ``rx_pacc_nosat`` is None) the
    SFD's symbols are subtracted: 5 (standard SFD at 850 kbps / 6.8 Mbps), 64 (standard,
    110 kbps), 10 / 18 / 82 for Decawave's SFD at 6.8 Mbps / 850 kbps / 110 kbps.
    """
    key = (sfd, int(data_rate_kbps))
    if key not in _SFD_PACC_ADJUST:
        raise InputError(f"no RXPACC correction for SFD {sfd!r} at {data_rate_kbps} kbps "
                         "(SFD standard or decawave; 110, 850 or 6800 kbps)")
    n = np.asarray(rx_pacc, dtype=float)
    hit = np.ones(n.shape, dtype=bool) if rx_pacc_nosat is None else \
        (np.asarray(rx_pacc_nosat, dtype=float) == n)
    return np.where(hit, n - _SFD_PACC_ADJUST[key], n)


def rx_level_dbm(cir_power, rx_pacc, prf_mhz: int = 64) -> np.ndarray:
    """RX level [dBm] = 10 log10(C 2^17 / N^2) - A (DW1000 manual 4.7.2)."""
    c = np.asarray(cir_power, dtype=float)
    n = np.asarray(rx_pacc, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        level = 10.0 * np.log10(c * 2.0**17 / n**2) - _a_db(prf_mhz)
    return np.where((c > 0) & (n > 0), level, np.nan)


def first_path_level_dbm(fp_amp1, fp_amp2, fp_amp3, rx_pacc, prf_mhz: int = 64) -> np.ndarray:
    """First-path level [dBm] = 10 log10((F1^2 + F2^2 + F3^2) / N^2) - A (manual 4.7.1)."""
    f1, f2, f3 = (np.asarray(v, dtype=float) for v in (fp_amp1, fp_amp2, fp_amp3))
    n = np.asarray(rx_pacc, dtype=float)
    power = f1**2 + f2**2 + f3**2
    with np.errstate(divide="ignore", invalid="ignore"):
        level = 10.0 * np.log10(power / n**2) - _a_db(prf_mhz)
    return np.where((power > 0) & (n > 0), level, np.nan)


def nlos_suspected(rx_dbm, fp_dbm, gap_db: float = NLOS_LEVEL_GAP_DB) -> np.ndarray:
    """True where the RX level exceeds the first-path level by more than ``gap_db``."""
    return (np.asarray(rx_dbm, dtype=float) - np.asarray(fp_dbm, dtype=float)) > gap_db


def in_linear_regime(rssi_dbm, prf_mhz: int = 64) -> np.ndarray:
    """True where the received level is in the bias model's linear regime (paper II-B)."""
    _a_db(prf_mhz)
    return np.asarray(rssi_dbm, dtype=float) < LINEAR_REGIME_MAX_DBM[int(prf_mhz)]


@dataclass(frozen=True)
class RegimeCheck:
    """Result of the linear-regime check of recorded samples."""

    ok: bool
    n: int
    n_outside: int
    limit_dbm: float
    strongest_dbm: float
    message: str


def check_linear_regime(rssi_dbm, prf_mhz: int = 64, what: str = "samples") -> RegimeCheck:
    """Were the samples recorded in the linear regime (below -84 dBm at 64 MHz PRF, -86 at 16)?

    Hardware-delay pairs must be: there the bias varies little with the level, so the
    delays do not depend on how well the bias shape is known.
    """
    r = np.asarray(rssi_dbm, dtype=float)
    r = r[np.isfinite(r)]
    inside = in_linear_regime(r, prf_mhz)
    limit = LINEAR_REGIME_MAX_DBM[int(prf_mhz)]
    outside = int((~inside).sum())
    strongest = float(r.max()) if len(r) else float("nan")
    if not len(r):
        return RegimeCheck(True, 0, 0, limit, strongest, f"no RX levels given for the {what}")
    if outside == 0:
        msg = f"all {len(r)} {what} below {limit:g} dBm (linear regime)"
    else:
        msg = (f"{outside} of {len(r)} {what} above {limit:g} dBm (strongest {strongest:.1f} dBm): "
               f"outside the linear regime at {prf_mhz} MHz PRF; move the devices further "
               "apart or lower the TX power")
    return RegimeCheck(outside == 0, int(len(r)), outside, limit, strongest, msg)
