"""DW1000 timestamp arithmetic: counter wrap, counter width, intervals between exchanges.

A DW1000 timestamp is a 40-bit counter of 15.65 ps ticks that wraps every 2^40 ticks
(17.2 s). Some logs keep only the low 32 bits (wrap every 67 ms), often stored as a signed
int32. Every difference of two timestamps is therefore taken modulo the counter width; an
interval longer than one wrap (successive exchanges) needs an independent clock, the host's
receive time, to count the wraps.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Mapping

import numpy as np

from app.core.ranging.constants import TICK_S, WRAP_32, WRAP_40
from app.errors import InputError

log = logging.getLogger(__name__)

COUNTER_BITS = (32, 40)


@dataclass(frozen=True)
class CounterChoice:
    """The counter width used for a set of timestamps and why it was chosen."""

    bits: int
    reason: str

    @property
    def wrap_ticks(self) -> int:
        """Ticks after which the counter starts again from zero."""
        return 1 << self.bits


def wrap_of(bits: int) -> int:
    """Counter period [ticks] of a ``bits``-wide counter (32 or 40)."""
    if bits == 40:
        return WRAP_40
    if bits == 32:
        return WRAP_32
    raise InputError(f"counter width must be 32 or 40 bits, not {bits}")


def wrap_diff(later: np.ndarray, earlier: np.ndarray, bits: int = 40) -> np.ndarray:
    """``(later - earlier) mod 2^bits`` [ticks], int64, elementwise.

    Works for signed int32 logs too: two's complement makes ``-5 mod 2^32 == 2^32 - 5``.
    """
    mask = np.int64(wrap_of(bits) - 1)
    return np.bitwise_and(np.asarray(later, dtype=np.int64) - np.asarray(earlier, dtype=np.int64), mask)


def low_bits(ticks: np.ndarray, bits: int = 32, signed: bool = False) -> np.ndarray:
    """The low ``bits`` of 40-bit timestamps as a log would keep them (optionally signed)."""
    v = np.bitwise_and(np.asarray(ticks, dtype=np.int64), np.int64(wrap_of(bits) - 1))
    if signed:
        half = np.int64(wrap_of(bits) >> 1)
        v = np.where(v >= half, v - np.int64(wrap_of(bits)), v)
    return v


def choose_counter_bits(
    columns: Mapping[str, np.ndarray], requested: str | int = "auto"
) -> CounterChoice:
    """Decide the counter width of logged timestamps.

    Parameters
    ----------
    columns : name -> int64 array of the timestamps that were present (empty cells removed).
    requested : ``"auto"``, 32 or 40.

    The automatic choice: a negative value can only come from a log of the low 32 bits
    stored as signed int32, so 32; a value of 2^32 or more needs the full 40 bits; when every
    value lies in [0, 2^32) the two readings give the same differences for every interval
    shorter than 67 ms (every reply delay), and 32 is the only reading under which a value
    that went down inside an exchange is a wrap rather than garbage, so 32.
    """
    values = [np.asarray(v, dtype=np.int64) for v in columns.values() if len(v)]
    lo = min((int(v.min()) for v in values), default=0)
    hi = max((int(v.max()) for v in values), default=0)
    if requested not in ("auto", None):
        bits = int(requested)
        wrap_of(bits)
        return CounterChoice(bits, f"--counter-bits {bits} given")
    if lo < 0 and hi >= WRAP_32:
        raise InputError(
            f"timestamps mix negative values (smallest {lo}, a signed 32-bit log) with values "
            f"of 2^32 or more (largest {hi}, a 40-bit log): the columns do not come from one counter"
        )
    if lo < 0:
        return CounterChoice(32, f"negative timestamps (smallest {lo}): a log of the low 32 bits "
                                 "stored as signed int32; differences are taken modulo 2^32")
    if hi >= WRAP_32:
        return CounterChoice(40, f"timestamps up to {hi} exceed 2^32: 40-bit DW1000 counters; "
                                 "differences are taken modulo 2^40")
    return CounterChoice(32, f"every timestamp is below 2^32 (largest {hi}): read as the low 32 "
                             "bits (identical results for intervals under 67 ms); use "
                             "--counter-bits 40 to override")


def out_of_range(values: np.ndarray, bits: int) -> np.ndarray:
    """Boolean mask of values that no ``bits``-wide counter log can hold.

    32-bit logs may be signed or unsigned: [-2^31, 2^32); 40-bit: [0, 2^40).
    """
    v = np.asarray(values, dtype=np.int64)
    if bits == 32:
        return (v < -(1 << 31)) | (v >= WRAP_32)
    return (v < 0) | (v >= WRAP_40)


def unwrap_intervals(
    delta_mod: np.ndarray,
    bits: int,
    host_dt_s: np.ndarray | None = None,
    *,
    margin: float = 0.4,
    tick_s: float = TICK_S,
) -> tuple[np.ndarray, np.ndarray]:
    """Whole intervals [ticks] from their value modulo the counter period.

    Parameters
    ----------
    delta_mod : (n,) int64, intervals modulo 2^bits [ticks].
    bits : counter width.
    host_dt_s : (n,) the same intervals measured by the host clock [s], NaN if unknown.
    margin : an interval whose host estimate is more than ``margin`` wraps away from the
        chosen count is ambiguous (the rounding limit is 0.5).

    Returns
    -------
    intervals : (n,) float64 [ticks] (NaN where not valid).
    valid : (n,) bool.

    Without host times a 40-bit interval is taken as shorter than one wrap (17.2 s); a
    32-bit one cannot be resolved (it wraps every 67 ms) and is not valid.
    """
    d = np.asarray(delta_mod, dtype=np.int64)
    wrap = wrap_of(bits)
    if host_dt_s is None:
        host = np.full(d.shape, np.nan)
    else:
        host = np.asarray(host_dt_s, dtype=float)
    known = np.isfinite(host)
    n_wraps = np.zeros(d.shape, dtype=np.int64)
    host_ticks = np.where(known, host, 0.0) / tick_s
    n_wraps[known] = np.round((host_ticks[known] - d[known]) / wrap).astype(np.int64)
    whole = d + n_wraps * wrap
    resid = np.abs(host_ticks - whole) / wrap
    valid = known & (resid <= margin) & (whole > 0)
    if bits == 40:
        valid |= ~known & (d > 0)
    out = np.where(valid, whole.astype(float), np.nan)
    return out, valid
