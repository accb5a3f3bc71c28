"""Shipped default coefficients (``calibration_db/rssi_bias_defaults.json``).

One source for the simulator, the bias correction and the calibration database's seed data.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from app.core.ranging.constants import CHANNELS, PRFS_MHZ
from app.errors import InputError
from app.resources import CALIBRATION_DB

_FILE = CALIBRATION_DB / "rssi_bias_defaults.json"



@dataclass(frozen=True)
class BiasCoefficients:
    """bias(rssi) = a1 tanh(a2 (rssi_dbm + a3)) + a4  [m] (paper eq. 8)."""

    a1: float
    a2: float
    a3: float
    a4: float


def band_of(channel: int) -> str:
    """UWB bandwidth class of a DW1000 channel: '500MHz' (1, 2, 3, 5) or '900MHz' (4, 7)."""
    if channel in (1, 2, 3, 5):
        return "500MHz"
    if channel in (4, 7):
        return "900MHz"
    raise InputError(f"UWB channel {channel} does not exist on the DW1000 (1, 2, 3, 4, 5 or 7)")


@lru_cache(maxsize=1)
def _load() -> dict:
    return json.loads(_FILE.read_text(encoding="utf-8"))


def default_bias(channel: int, prf_mhz: int) -> BiasCoefficients:
    """Shipped a1..a4 for a UWB configuration (a4: the table's offset, device-specific)."""
    if prf_mhz not in PRFS_MHZ:
        raise InputError(f"PRF {prf_mhz} MHz does not exist on the DW1000 (16 or 64)")
    band = band_of(channel)
    for row in _load()["coefficients"]:
        if row["band"] == band and row["prf_mhz"] == prf_mhz:
            return BiasCoefficients(row["a1"], row["a2"], row["a3"], row["a4"])
    raise InputError(f"no shipped bias coefficients for channel {channel}, PRF {prf_mhz} MHz")


def published_bias_table(channel: int, prf_mhz: int) -> tuple[np.ndarray, np.ndarray]:
    """APS011 Table 2: (rsl_dbm (18,), bias_m (18,)) for the configuration's band and PRF."""
    doc = _load()
    key = f"{band_of(channel)}/{prf_mhz}"
    return (np.asarray(doc["table_rsl_dbm"], dtype=float),
            np.asarray(doc["table_bias_mm"][key], dtype=float) / 1000.0)
