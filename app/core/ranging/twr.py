"""Two-way ranging from DW1000 timestamps (paper Section II, eq. 1, 2, 7) and its error models.

Notation of the paper's Fig. 1, all intervals in device ticks (15.65 ps):

- R_A = resp_rx - poll_tx   round trip seen by the initiator A (A's clock)
- D_B = resp_tx - poll_rx   reply delay of the responder B (B's clock)
- D_A = final_tx - resp_rx  reply delay of A (A's clock)
- R_B = final_rx - resp_tx  round trip seen by B (B's clock)

Every function is vectorised over arrays of exchanges. The error models (eq. 3, 4, 11, 12)
give the time-of-flight error [s] for known clock offsets and hardware delays: measured
minus true, so a positive value lengthens the range.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Mapping

import numpy as np

from app.core.ranging.constants import SPEED_OF_LIGHT_AIR_M_S, TICK_S
from app.core.ranging.timestamps import wrap_diff, wrap_of

log = logging.getLogger(__name__)

PPM = 1e-6

#: Labels of the clock-ratio source codes (index = code) in :class:`TwrRanges`.
RATIO_SOURCES = ("", "final", "successive", "given")
SOURCE_NONE, SOURCE_FINAL, SOURCE_SUCCESSIVE, SOURCE_GIVEN = range(4)


@dataclass(frozen=True)
class Intervals:
    """The four intervals of an array of exchanges, (n,) float64 [ticks], NaN where missing.

    ``has_final`` (n,) bool: all four are there, so the Final's DS-TWR is possible.
    """

    round_a: np.ndarray
    reply_b: np.ndarray
    reply_a: np.ndarray
    round_b: np.ndarray
    has_final: np.ndarray = None  # type: ignore[assignment]

    def __post_init__(self) -> None:
        if self.has_final is None:
            ok = np.isfinite(self.round_a) & np.isfinite(self.reply_b)
            ok &= np.isfinite(self.reply_a)
            ok &= np.isfinite(self.round_b)
            object.__setattr__(self, "has_final", ok)


def _interval(stamps: Mapping[str, np.ndarray], missing: Mapping[str, np.ndarray],
              later: str, earlier: str, bits: int, n: int) -> tuple[np.ndarray, np.ndarray | None]:
    """One interval [ticks] (float64) and its mask of missing entries (None: none missing)."""
    if later not in stamps or earlier not in stamps:
        return np.full(n, np.nan), np.ones(n, dtype=bool)
    d = wrap_diff(stamps[later], stamps[earlier], bits).astype(np.float64)
    gone = None
    for name in (later, earlier):
        if name in missing and np.any(missing[name]):
            m = np.asarray(missing[name], dtype=bool)
            gone = m.copy() if gone is None else (gone | m)
    if gone is not None:
        d[gone] = np.nan
    return d, gone


def exchange_intervals(
    stamps: Mapping[str, np.ndarray],
    bits: int = 40,
    missing: Mapping[str, np.ndarray] | None = None,
) -> Intervals:
    """R_A, D_B, D_A, R_B from the six timestamps, each difference modulo 2^bits.

    Parameters
    ----------
    stamps : ``poll_tx, poll_rx, resp_tx, resp_rx[, final_tx, final_rx]`` -> (n,) int64 [ticks].
    bits : counter width (32 or 40).
    missing : the same names -> (n,) bool, True where the cell was empty.
    """
    missing = missing or {}
    n = len(next(iter(stamps.values())))
    names = (("resp_rx", "poll_tx"), ("resp_tx", "poll_rx"), ("final_tx", "resp_rx"),
             ("final_rx", "resp_tx"))
    parts = [_interval(stamps, missing, later, earlier, bits, n) for later, earlier in names]
    complete = np.ones(n, dtype=bool)
    for _, gone in parts:
        if gone is not None:
            complete &= ~gone
    return Intervals(*(d for d, _ in parts), has_final=complete)


#: Largest believable |responder_ppm|: IEEE 802.15.4 allows +-20 ppm per crystal.
MAX_RELATIVE_PPM = 100.0


def final_ratio(iv: Intervals) -> np.ndarray:
    """Responder over initiator clock rate from each exchange's Final: (R_B + D_B) / (R_A + D_A).

    This is 1 / f_AB of eq. 5: Poll to Final measured by the responder and by the initiator.
    """
    num = np.add(iv.round_b, iv.reply_b)
    num /= np.add(iv.round_a, iv.reply_a)
    return num


def ss_twr_tof(round_a: np.ndarray, reply_b: np.ndarray) -> np.ndarray:
    """Eq. 1: T_ToF = (R_A - D_B) / 2, same unit as the inputs."""
    tof = np.subtract(round_a, reply_b, dtype=np.float64)
    tof *= 0.5
    return tof


def ds_twr_tof(round_a: np.ndarray, reply_b: np.ndarray, reply_a: np.ndarray,
               round_b: np.ndarray) -> np.ndarray:
    """Eq. 2: T_ToF = (R_A R_B - D_A D_B) / (R_A + D_A + R_B + D_B), in float64.

    The operations and their order are those of Decawave's DS-TWR example on the four
    wrapped differences converted to double, so a firmware distance is reproduced bit for bit
    (up to its own final rounding).
    """
    ra = np.asarray(round_a, dtype=np.float64)
    rb = np.asarray(round_b, dtype=np.float64)
    da = np.asarray(reply_a, dtype=np.float64)
    db = np.asarray(reply_b, dtype=np.float64)
    # in place, in the order of (ra * rb - da * db) / (((ra + rb) + da) + db)
    num = ra * rb
    num -= da * db
    den = ra + rb
    den += da
    den += db
    num /= den
    return num


def ss_twr_cfo_tof(round_a: np.ndarray, reply_b: np.ndarray, clock_factor: np.ndarray) -> np.ndarray:
    """Eq. 7: SS-TWR with relative clock calibration, T_ToF = (R_A - D_B f_AB) / 2.

    ``clock_factor`` is f_AB of eq. 5 (A's clock over B's): it expresses B's reply delay in
    A's clock, which removes the D_B (eps_A - eps_B) term of eq. 3.
    """
    tof = np.multiply(reply_b, clock_factor, dtype=np.float64)
    np.subtract(round_a, tof, out=tof)
    tof *= 0.5
    return tof


def tof_to_m(tof_ticks: np.ndarray, speed_of_light: float = SPEED_OF_LIGHT_AIR_M_S) -> np.ndarray:
    """Time of flight [ticks] to distance [m]: tof x TICK_S x c (Decawave's order)."""
    d = np.multiply(tof_ticks, TICK_S, dtype=np.float64)
    d *= speed_of_light
    return d


# --- error models: time-of-flight error [s], measured minus true -----------------------------

def ss_twr_cfo_error_s(tof_s, reply_b_s, ppm_a, ppm_b):
    """Eq. 3: SS-TWR error from clock offsets, T eps_A + D_B (eps_A - eps_B) / 2.

    ``ppm_a``, ``ppm_b``: clock offsets [ppm], positive when the clock runs fast; ``reply_b_s``
    the responder's reply delay [s].
    """
    ea = np.asarray(ppm_a, dtype=float) * PPM
    eb = np.asarray(ppm_b, dtype=float) * PPM
    return np.asarray(tof_s, dtype=float) * ea + 0.5 * np.asarray(reply_b_s, dtype=float) * (ea - eb)


def ds_twr_cfo_error_s(tof_s, ppm_a, ppm_b):
    """Eq. 4: DS-TWR error from clock offsets, T (eps_A + eps_B) / 2."""
    return 0.5 * np.asarray(tof_s, dtype=float) * (np.asarray(ppm_a, dtype=float)
                                                   + np.asarray(ppm_b, dtype=float)) * PPM


def ss_twr_cfo_calibrated_error_s(tof_s, ppm_a):
    """Eq. 7: error left after relative clock calibration, T eps_A."""
    return np.asarray(tof_s, dtype=float) * np.asarray(ppm_a, dtype=float) * PPM


def ss_twr_hw_error_s(delay_a_s, delay_b_s):
    """Eq. 11: SS-TWR error from hardware delays X = X_T + X_R, (X_A + X_B) / 2."""
    return 0.5 * (np.asarray(delay_a_s, dtype=float) + np.asarray(delay_b_s, dtype=float))


def ds_twr_hw_error_s(round_a, reply_b, reply_a, round_b, delay_a_s, delay_b_s):
    """Eq. 12: DS-TWR error from hardware delays.

    ((R_B + D_B) X_A + (R_A + D_A) X_B) / (R_A + R_B + D_A + D_B); the intervals in any one
    unit (they only enter as ratios).
    """
    ra, db, da, rb = (np.asarray(v, dtype=float) for v in (round_a, reply_b, reply_a, round_b))
    xa = np.asarray(delay_a_s, dtype=float)
    xb = np.asarray(delay_b_s, dtype=float)
    return ((rb + db) * xa + (ra + da) * xb) / (ra + rb + da + db)


# --- ranges of an array of exchanges ---------------------------------------------------------

@dataclass(frozen=True)
class TwrRanges:
    """Ranges of n exchanges; each (n,) float64, NaN where it cannot be computed.

    ds_twr_m (eq. 2), ss_twr_m (eq. 1, uncorrected), ss_twr_cfo_m (eq. 7), responder_ppm:
    1e6 x (responder interval / initiator interval - 1), positive when the responder's clock
    runs fast. ``ratio_source`` (n,) int8 codes into :data:`RATIO_SOURCES`: final (eq. 5 from
    the exchange's own Final), successive (from successive exchanges of the pair), given, or
    none.
    """

    ds_twr_m: np.ndarray
    ss_twr_m: np.ndarray
    ss_twr_cfo_m: np.ndarray
    responder_ppm: np.ndarray
    ratio_source: np.ndarray

    @property
    def ratio_source_labels(self) -> np.ndarray:
        """(n,) object array of the source labels ("" where no ratio)."""
        return np.asarray(RATIO_SOURCES, dtype=object)[self.ratio_source]


def ranges(
    iv: Intervals,
    responder_ratio: np.ndarray | None = None,
    ratio_source: np.ndarray | None = None,
    speed_of_light: float = SPEED_OF_LIGHT_AIR_M_S,
) -> TwrRanges:
    """Every range of the exchanges from their intervals.

    Parameters
    ----------
    iv : the exchanges' intervals.
    responder_ratio : (n,) responder clock rate over initiator clock rate (1 / f_AB), NaN
        where unknown; None: none known.
    ratio_source : (n,) int codes into :data:`RATIO_SOURCES` (none where the ratio is NaN);
        default "given" where a ratio is known.
    """
    n = len(iv.round_a)
    ds = tof_to_m(ds_twr_tof(iv.round_a, iv.reply_b, iv.reply_a, iv.round_b), speed_of_light)
    half_m = 0.5 * TICK_S * speed_of_light  # metres per tick of round trip
    ss = np.subtract(iv.round_a, iv.reply_b)  # eq. 1
    ss *= half_m
    if responder_ratio is None:
        ratio = np.full(n, np.nan)
    else:
        ratio = np.asarray(responder_ratio, dtype=float)
    if ratio_source is None:
        source = np.where(np.isfinite(ratio), SOURCE_GIVEN, SOURCE_NONE).astype(np.int8)
    else:  # the caller's codes, which say none where the ratio is NaN
        source = np.asarray(ratio_source, dtype=np.int8)
    cfo = np.divide(iv.reply_b, ratio)  # eq. 7: D_B f_AB, in the initiator's clock
    np.subtract(iv.round_a, cfo, out=cfo)
    cfo *= half_m
    ppm = ratio - 1.0
    ppm *= 1.0 / PPM
    return TwrRanges(ds_twr_m=ds, ss_twr_m=ss, ss_twr_cfo_m=cfo, responder_ppm=ppm,
                     ratio_source=source)


def ranges_from_stamps(
    stamps: Mapping[str, np.ndarray],
    bits: int = 40,
    *,
    missing: Mapping[str, np.ndarray] | None = None,
    use_final: bool = True,
    fallback_ratio: np.ndarray | None = None,
    speed_of_light: float = SPEED_OF_LIGHT_AIR_M_S,
    chunk: int = 16384,
    integer_tof: bool = False,
) -> TwrRanges:
    """Every range straight from the timestamps: the fast path, same results as :func:`ranges`.

    Parameters
    ----------
    stamps, bits, missing : as :func:`exchange_intervals` (all six timestamps for DS-TWR).
    use_final : take the clock ratio from each exchange's Final where it has one (eq. 5).
    fallback_ratio : (n,) responder/initiator ratio for the other rows (e.g. from successive
        exchanges, :func:`app.core.ranging.clock.successive_ratio`), NaN where unknown.
    chunk : exchanges per block; blocks this size keep the temporaries in the CPU cache, and
        every result is written in place into its output array.
    integer_tof : cut the DS-TWR time of flight to whole ticks (towards zero) before scaling,
        as firmware that stores it in an int64 does; off: eq. 2 in float64.
    """
    missing = {k: np.asarray(v, dtype=bool) for k, v in (missing or {}).items() if np.any(v)}
    n = len(next(iter(stamps.values())))
    ds, ss, cfo, ppm = (np.empty(n) for _ in range(4))
    source = np.zeros(n, dtype=np.int8)
    lo, hi = 1.0 - MAX_RELATIVE_PPM * PPM, 1.0 + MAX_RELATIVE_PPM * PPM
    half_m = 0.5 * TICK_S * speed_of_light
    mask = np.int64(wrap_of(bits) - 1)
    pairs = (("resp_rx", "poll_tx"), ("resp_tx", "poll_rx"), ("final_tx", "resp_rx"),
             ("final_rx", "resp_tx"))
    size = max(1, int(chunk))
    ibuf = np.empty(size, dtype=np.int64)
    fbuf = [np.empty(size) for _ in range(6)]
    for start in range(0, n, size):
        stop = min(n, start + size)
        m = stop - start
        iv = []
        for j, (later, earlier) in enumerate(pairs):
            out = fbuf[j][:m]
            if later in stamps and earlier in stamps:
                t = ibuf[:m]
                np.subtract(stamps[later][start:stop], stamps[earlier][start:stop], out=t)
                np.bitwise_and(t, mask, out=t)
                out[:] = t
                for name in (later, earlier):
                    if name in missing:
                        out[missing[name][start:stop]] = np.nan
            else:
                out.fill(np.nan)
            iv.append(out)
        ra, db, da, rb = iv
        tmp, den = fbuf[4][:m], fbuf[5][:m]
        # eq. 2 in the order of ds_twr_tof, then x TICK_S x c as tof_to_m
        d = ds[start:stop]
        np.multiply(ra, rb, out=d)
        np.multiply(da, db, out=tmp)
        d -= tmp
        np.add(ra, rb, out=den)
        den += da
        den += db
        d /= den
        if integer_tof:
            np.trunc(d, out=d)
        d *= TICK_S
        d *= speed_of_light
        e = ss[start:stop]  # eq. 1
        np.subtract(ra, db, out=e)
        e *= half_m
        r = ppm[start:stop]  # holds the ratio until the end of the block
        if fallback_ratio is not None:
            r[:] = fallback_ratio[start:stop]
            source[start:stop][np.isfinite(r)] = SOURCE_SUCCESSIVE
        else:
            r.fill(np.nan)
        if use_final:
            np.add(rb, db, out=tmp)  # final_ratio, eq. 5 inverted
            np.add(ra, da, out=den)
            tmp /= den
            ok = tmp >= lo  # NaN (no Final) compares False
            ok &= tmp <= hi
            np.copyto(r, tmp, where=ok)
            source[start:stop][ok] = SOURCE_FINAL
        f = cfo[start:stop]  # eq. 7
        np.divide(db, r, out=f)
        np.subtract(ra, f, out=f)
        f *= half_m
        r -= 1.0
        r *= 1.0 / PPM
    return TwrRanges(ds_twr_m=ds, ss_twr_m=ss, ss_twr_cfo_m=cfo, responder_ppm=ppm,
                     ratio_source=source)
