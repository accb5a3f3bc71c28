"""Clock calibration (paper Section II-A): clock factor (eq. 5), offset in ppm (eq. 6).

Two sources of the ratio between the responder's and the initiator's clock:

- the exchange's own Final message: R_A + D_A and R_B + D_B are the same stretch of time
  (Poll to Final) measured by each clock (eq. 5);
- successive exchanges of the same pair: the interval between two Polls measured by the
  initiator (poll_tx increments) and by the responder (poll_rx increments). Over ~0.1 s this
  is far more precise than one exchange (timestamp noise / interval), but the intervals are
  longer than a 32-bit wrap, so the host's receive times count the wraps.

Absolute calibration against a reference-clock device returns each other device's
clock_ppm with its standard deviation.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Mapping

import numpy as np

from app.core.ranging.timestamps import unwrap_intervals, wrap_diff
from app.core.ranging.twr import (MAX_RELATIVE_PPM, PPM, SOURCE_FINAL, SOURCE_NONE, SOURCE_SUCCESSIVE,
                          Intervals, final_ratio)
from app.errors import InputError

log = logging.getLogger(__name__)

RATIO_MODES = ("auto", "final", "successive", "none")


def clock_factor(round_a, reply_a, round_b, reply_b) -> np.ndarray:
    """Eq. 5: f_AB = (R_A + D_A) / (R_B + D_B), A's clock rate over B's."""
    return (np.asarray(round_a, dtype=float) + np.asarray(reply_a, dtype=float)) / (
        np.asarray(round_b, dtype=float) + np.asarray(reply_b, dtype=float))


def clock_offset_ppm(factor) -> np.ndarray:
    """Eq. 6: eps = 1e6 (f - 1) [ppm] of the device whose clock is in the numerator."""
    return (np.asarray(factor, dtype=float) - 1.0) / PPM


def _window_median(values: np.ndarray, owner: np.ndarray, row_owner: np.ndarray,
                   half: int) -> np.ndarray:
    """Median of ``values[p-half : p+half]`` restricted to entries of the row's own group.

    ``values`` (m,) with NaN for unusable entries, ``owner`` (m,) their group; rows p = 0..m
    (one more than values), ``row_owner`` (m + 1,). NaN where no entry qualifies.
    """
    m = len(values)
    pad_v = np.concatenate([np.full(half, np.nan), values, np.full(half, np.nan)])
    pad_o = np.concatenate([np.full(half, -1), owner, np.full(half, -1)])
    width = 2 * half
    win_v = np.lib.stride_tricks.sliding_window_view(pad_v, width)[: m + 1]
    win_o = np.lib.stride_tricks.sliding_window_view(pad_o, width)[: m + 1]
    w = np.where(win_o == row_owner[:, None], win_v, np.nan)
    w = np.sort(w, axis=1)  # NaN sorts last
    count = np.isfinite(w).sum(axis=1)
    lo = np.clip((count - 1) // 2, 0, width - 1)
    hi = np.clip(count // 2, 0, width - 1)
    rows = np.arange(m + 1)
    med = 0.5 * (w[rows, lo] + w[rows, hi])
    med[count == 0] = np.nan
    return med


def successive_ratio(
    stamps: Mapping[str, np.ndarray],
    bits: int,
    *,
    missing: Mapping[str, np.ndarray] | None = None,
    pair: np.ndarray | None = None,
    time_s: np.ndarray | None = None,
    window: int = 4,
    max_ppm: float = MAX_RELATIVE_PPM,
) -> np.ndarray:
    """Responder over initiator clock rate from successive exchanges of each pair.

    Parameters
    ----------
    stamps : ``poll_tx, poll_rx, resp_tx, resp_rx`` -> (n,) int64 [ticks].
    bits : counter width.
    missing : name -> (n,) bool of empty cells.
    pair : (n,) labels; exchanges of one ordered (initiator, responder) pair share a label.
    time_s : (n,) host receive time [s] (NaN unknown); counts the wraps, and orders the rows
        when no time is missing (else the rows stay in their given order).
    window : each row takes the median over up to ``2 window`` neighbouring intervals of its
        pair (robust to a lost or mismatched exchange).
    max_ppm : interval ratios beyond this are discarded as impossible.

    Returns
    -------
    (n,) float64 ratio, NaN where no interval of the pair was usable.
    """
    missing = missing or {}
    n = len(stamps["poll_tx"])
    if n < 2:
        return np.full(n, np.nan)
    gid = (np.zeros(n, dtype=np.int64) if pair is None
           else np.unique(np.asarray(pair, dtype=object).astype(str), return_inverse=True)[1])
    t = None if time_s is None else np.asarray(time_s, dtype=float)
    # host times order the rows only when every row has one; otherwise the file's order
    key = t if t is not None and np.all(np.isfinite(t)) else np.arange(n)
    order = np.lexsort((np.arange(n), key, gid))
    g = gid[order]
    same = g[1:] == g[:-1]
    host_dt = None if t is None else (t[order][1:] - t[order][:-1])
    estimates = []
    for init_name, resp_name in (("poll_tx", "poll_rx"), ("resp_rx", "resp_tx")):
        if init_name not in stamps or resp_name not in stamps:
            continue
        ok = np.ones(n, dtype=bool)
        for name in (init_name, resp_name):
            if name in missing:
                ok &= ~np.asarray(missing[name], dtype=bool)
        ok_o = ok[order]
        usable = same & ok_o[1:] & ok_o[:-1]
        si = np.asarray(stamps[init_name], dtype=np.int64)[order]
        sr = np.asarray(stamps[resp_name], dtype=np.int64)[order]
        di, vi = unwrap_intervals(wrap_diff(si[1:], si[:-1], bits), bits, host_dt)
        dr, vr = unwrap_intervals(wrap_diff(sr[1:], sr[:-1], bits), bits, host_dt)
        with np.errstate(invalid="ignore", divide="ignore"):
            r = dr / di
        good = usable & vi & vr & (np.abs(r - 1.0) <= max_ppm * PPM)
        estimates.append(np.where(good, r, np.nan))
    if not estimates:
        return np.full(n, np.nan)
    stack = np.vstack(estimates)
    count = np.isfinite(stack).sum(axis=0)
    per_interval = np.where(count > 0, np.nansum(stack, axis=0) / np.maximum(count, 1), np.nan)
    med = _window_median(per_interval, g[:-1], g, max(1, int(window)))
    out = np.full(n, np.nan)
    out[order] = med
    return out


def clock_ratios(
    iv: Intervals,
    stamps: Mapping[str, np.ndarray],
    bits: int,
    mode: str = "auto",
    *,
    missing: Mapping[str, np.ndarray] | None = None,
    pair: np.ndarray | None = None,
    time_s: np.ndarray | None = None,
    window: int = 4,
) -> tuple[np.ndarray, np.ndarray]:
    """Responder/initiator clock ratio per exchange and where it came from.

    ``mode``: ``final`` (eq. 5 from the exchange's Final), ``successive`` (successive
    exchanges of the pair), ``auto`` (Final where present, otherwise successive), ``none``.
    Returns (ratio (n,) float64 NaN unknown, source (n,) int8 codes into
    :data:`app.core.ranging.twr.RATIO_SOURCES`).
    """
    if mode not in RATIO_MODES:
        raise InputError(f"clock ratio mode must be one of {', '.join(RATIO_MODES)}, not {mode!r}")
    n = len(iv.round_a)
    ratio = np.full(n, np.nan)
    source = np.full(n, SOURCE_NONE, dtype=np.int8)
    if mode == "none":
        return ratio, source
    if mode in ("auto", "final"):
        fr = final_ratio(iv)
        ok = iv.has_final & (np.abs(fr - 1.0) <= MAX_RELATIVE_PPM * PPM)
        ratio = np.where(ok, fr, np.nan)
        source[ok] = SOURCE_FINAL
    if mode in ("auto", "successive"):
        need = ~np.isfinite(ratio)
        if need.any():
            sr = successive_ratio(stamps, bits, missing=missing, pair=pair, time_s=time_s,
                                  window=window)
            fill = need & np.isfinite(sr)
            ratio[fill] = sr[fill]
            source[fill] = SOURCE_SUCCESSIVE
    return ratio, source


@dataclass(frozen=True)
class ClockOffset:
    """A device's crystal offset against the reference clock.

    clock_ppm: positive when the device's clock runs fast; std_ppm: standard deviation of
    that estimate (scatter / sqrt(n)); scatter_ppm: standard deviation of one exchange's
    value; n: exchanges used.
    """

    device: str
    clock_ppm: float
    std_ppm: float
    scatter_ppm: float
    n: int


def absolute_clock_offsets(
    initiator: np.ndarray, responder: np.ndarray, iv: Intervals, reference: str,
    *, reject_mad: float = 5.0,
) -> tuple[ClockOffset, ...]:
    """Absolute clock calibration (paper Fig. 2, eq. 5-6) against a reference-clock device.

    Parameters
    ----------
    initiator, responder : (n,) device ids of each exchange.
    iv : the exchanges' intervals (only exchanges with their Final are used).
    reference : id of the device fed by the reference clock.
    reject_mad : exchanges further than this many robust standard deviations from the
        device's median are left out.

    Each exchange between the reference B and a device A gives eps_A = 1e6 (f_AB - 1)
    (eq. 6) with f_AB the device's interval over the reference's.
    """
    init = np.asarray(initiator, dtype=object).astype(str)
    resp = np.asarray(responder, dtype=object).astype(str)
    fac = clock_factor(iv.round_a, iv.reply_a, iv.round_b, iv.reply_b)
    ok = iv.has_final & np.isfinite(fac)
    # f_AB is initiator over responder; when the reference initiated, invert it.
    dev_over_ref = np.where(resp == reference, fac, 1.0 / fac)
    device = np.where(resp == reference, init, resp)
    use = ok & ((resp == reference) ^ (init == reference))
    if not use.any():
        raise InputError(f"no complete exchange (with its Final) involves the reference device "
                         f"{reference!r}: absolute clock calibration needs them")
    out = []
    for dev in dict.fromkeys(device[use]):
        v = clock_offset_ppm(dev_over_ref[use & (device == dev)])
        med = float(np.median(v))
        mad = 1.4826 * float(np.median(np.abs(v - med)))
        if mad > 0:
            v = v[np.abs(v - med) <= reject_mad * mad]
        scatter = float(np.std(v, ddof=1)) if len(v) > 1 else float("nan")
        std = scatter / np.sqrt(len(v)) if len(v) > 1 else float("nan")
        out.append(ClockOffset(str(dev), float(np.mean(v)), std, scatter, int(len(v))))
    return tuple(out)
