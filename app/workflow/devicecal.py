"""Device calibration on site: hardware-delay pairs, clock offsets, the database (paper II).

* Hardware delays (II-C): devices are put in pairs at a laser-measured distance, far enough
  apart that the received level is in the bias model's linear regime (below -84 dBm at
  64 MHz PRF, -86 dBm at 16 MHz). Three devices ranging to each other (an odd cycle) make
  every delay identifiable; each further device is paired with two calibrated ones, or
  with devices the database already knows (their delays are then references).
* RSSI bias (II-B): the shipped a1..a3 of the configuration from the database; the delays
  absorb the global shift a4 (stored as a4 = 0 with the delays).
* Clock offsets (II-A): the relative offset from every exchange's own timestamps (eq. 5),
  combined over the network into one offset per device against a reference device. When
  that device is fed by a reference clock the offsets are absolute (eq. 6).
"""

from __future__ import annotations

import itertools
import logging
import math
import time
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from app.core.ranging.constants import DEFAULT_ANTENNA_DELAY_TICKS
from app.core.site.flow import DeviceCal, DeviceStatus
from app.core.ranging.hwdelay import DelayResult, antenna_delay_ticks, estimate_delays
from app.core.ranging.power import LINEAR_REGIME_MAX_DBM, check_linear_regime
from app.errors import CalibrationError
from app.link import protocol as P
from app.workflow.collect import Exchanges

log = logging.getLogger(__name__)

#: Typical RX level of DW1000 modules 1 m apart at 15 dB TX gain [dBm]; free space loses
#: 20 dB per decade of distance. Only used to suggest how far apart to put a pair.
LEVEL_AT_1M_DBM = -58.0
#: Suggested pair distances aim this far below the linear-regime limit [dB].
REGIME_MARGIN_DB = 2.0
#: Complete DS-TWR exchanges recorded per pair (both directions together).
PAIR_EXCHANGES = 60
#: Pair exchanges further than this from the laser distance are left out [m]: the devices
#: were still being moved (hardware delays and the bias shift a range by decimetres at most).
PAIR_GUARD_M = 0.5


def suggested_pair_distance_m(prf_mhz: int, tx_power_db: float = 15.0) -> float:
    """How far apart to put a hardware-delay pair [m] so it ranges in the linear regime."""
    target = LINEAR_REGIME_MAX_DBM[int(prf_mhz)] - REGIME_MARGIN_DB
    at_1m = LEVEL_AT_1M_DBM + (tx_power_db - 15.0)
    return float(math.ceil(10.0 ** ((at_1m - target) / 20.0)))


def plan_pairs(devices: Sequence[str], known: Sequence[str] = (), avoid=frozenset(),
               partners: int = 2) -> list[tuple[str, str]]:
    """Pairs (reference, device) to record so every device's delay is determined.

    Parameters
    ----------
    devices : the devices to calibrate.
    known : devices whose delay the database has (references).
    avoid : frozensets of two devices that cannot be paired (no clear line of sight).
    partners : calibrated partners per further device (2: each is checked by two).

    Without references the first three devices that can all be paired form the triangle
    (paper II-C: three equations, three unknowns); every further device is paired with up to
    ``partners`` of the triangle (or of the known devices).
    """
    todo = [d for d in dict.fromkeys(devices) if d not in known]
    if not todo:
        return []
    ok = lambda a, b: frozenset((a, b)) not in avoid  # noqa: E731 - tiny predicate
    pairs: list[tuple[str, str]] = []
    refs = [k for k in known if k not in todo]
    if not refs:
        if len(todo) < 3:
            raise CalibrationError(f"hardware delays need at least three devices ranging to each "
                                   f"other (or one calibrated before); only {', '.join(todo)}")
        tri = next((t for t in itertools.combinations(todo, 3)
                    if all(ok(a, b) for a, b in itertools.combinations(t, 2))), None)
        if tri is None:
            raise CalibrationError("no three devices can be paired with a clear line of sight")
        pairs += [(tri[0], tri[1]), (tri[1], tri[2]), (tri[0], tri[2])]
        refs = list(tri)
        todo = [d for d in todo if d not in tri]
    for d in todo:
        chosen = [r for r in refs if ok(r, d)][:max(1, partners)]
        if not chosen:
            raise CalibrationError(f"{d} cannot be paired with any calibrated device")
        pairs += [(r, d) for r in chosen]
    return pairs


@dataclass(frozen=True, eq=False)
class PairRecording:
    """One pair at one laser distance: DS-TWR ranges (n,) [m] and RX levels (n,) [dBm]."""

    a: str
    b: str
    true_m: float
    measured_m: np.ndarray
    rssi_dbm: np.ndarray

    @property
    def n(self) -> int:
        return int(self.measured_m.size)


def pair_count(ex: Exchanges, a: str, b: str, since: float, true_m: float | None = None,
               guard_m: float = PAIR_GUARD_M) -> int:
    """Complete DS-TWR exchanges between a and b received after host time ``since``
    (within ``guard_m`` of the laser distance ``true_m`` when it is given)."""
    sel = ex.between(a, b) & ex.ds & (ex.time_s >= since)
    if true_m is not None:
        sel &= np.abs(ex.range_m - true_m) <= guard_m
    return int(np.count_nonzero(sel))


def pair_recording(ex: Exchanges, a: str, b: str, true_m: float, since: float,
                   until: float = math.inf, guard_m: float = PAIR_GUARD_M) -> PairRecording:
    """The ranges a and b measured while they were ``true_m`` apart."""
    sel = ex.between(a, b) & ex.ds & (ex.time_s >= since) & (ex.time_s <= until)
    sel &= np.isfinite(ex.range_m)
    sel &= np.abs(ex.range_m - true_m) <= guard_m
    return PairRecording(a, b, float(true_m), ex.range_m[sel].copy(), ex.rssi_dbm[sel].copy())


def regime_message(rec: PairRecording, prf_mhz: int) -> tuple[bool, str]:
    """Was the pair in the linear regime? (ok, one line for the technician)."""
    check = check_linear_regime(rec.rssi_dbm, prf_mhz, what=f"exchanges of {rec.a}-{rec.b}")
    return check.ok, check.message


def estimate(pairs: Sequence[PairRecording], shape, references: Mapping[str, float] | None = None,
             progress=None, should_stop=None) -> DelayResult:
    """Hardware delays (eq. 9-12) from the recorded pairs, the bias shape removed first."""
    a, b, meas, true, rssi = [], [], [], [], []
    for p in pairs:
        a += [p.a] * p.n
        b += [p.b] * p.n
        meas.append(p.measured_m)
        rssi.append(p.rssi_dbm)
        true.append(np.full(p.n, p.true_m))
    if not a:
        raise CalibrationError("no pair was recorded")
    return estimate_delays(a, b, np.concatenate(meas), np.concatenate(true),
                           rssi_dbm=np.concatenate(rssi), shape=shape,
                           references=dict(references or {}),
                           progress=(lambda f: progress(f, "hardware delays")) if progress else None,
                           should_stop=should_stop)


@dataclass(frozen=True)
class ClockEstimate:
    """A device's crystal offset against the reference device [ppm] with its std."""

    device: str
    clock_ppm: float
    std_ppm: float
    n: int


def clock_offsets(ex: Exchanges, reference: str, min_exchanges: int = 10) -> dict[str, ClockEstimate]:
    """One clock offset per device against ``reference`` from every exchange's own ratio.

    Each exchange between i (initiator) and j gives responder_ppm ~ eps_j - eps_i (eq. 5);
    the medians of every pair are combined by least squares with eps_reference = 0.
    """
    ok = np.isfinite(ex.ppm) & ex.ds
    if reference not in ex.ids:
        raise CalibrationError(f"the clock reference {reference} took part in no exchange")
    keys = ex.a[ok].astype(np.int64) * len(ex.ids) + ex.b[ok]
    ppm = ex.ppm[ok]
    rows = []
    for key in np.unique(keys):
        v = ppm[keys == key]
        if v.size < min_exchanges:
            continue
        med = float(np.median(v))
        mad = 1.4826 * float(np.median(np.abs(v - med)))
        v = v[np.abs(v - med) <= 5 * mad] if mad > 0 else v
        rows.append((int(key // len(ex.ids)), int(key % len(ex.ids)), float(np.mean(v)),
                     float(np.std(v, ddof=1) / np.sqrt(v.size)) if v.size > 1 else 1.0, v.size))
    ref = ex.ids.index(reference)
    devs = sorted({i for r in rows for i in r[:2]})
    if ref not in devs:
        raise CalibrationError(f"the clock reference {reference} has too few exchanges")
    unknown = [d for d in devs if d != ref]
    col = {d: k for k, d in enumerate(unknown)}
    if not unknown:
        return {}
    m = np.zeros((len(rows), len(unknown)))
    y = np.zeros(len(rows))
    w = np.zeros(len(rows))
    for k, (i, j, val, std, _) in enumerate(rows):
        if j in col:
            m[k, col[j]] = 1.0
        if i in col:
            m[k, col[i]] = -1.0
        y[k], w[k] = val, 1.0 / max(std, 1e-4)
    sol, *_ = np.linalg.lstsq(m * w[:, None], y * w, rcond=None)
    cov = np.linalg.pinv((m * w[:, None]).T @ (m * w[:, None]))
    resid = (m @ sol - y) * w
    dof = max(1, len(rows) - len(unknown))
    scale = max(1.0, float(resid @ resid) / dof)
    counts = {d: sum(r[4] for r in rows if d in r[:2]) for d in unknown}
    return {ex.ids[d]: ClockEstimate(ex.ids[d], float(sol[col[d]]),
                                     float(math.sqrt(max(cov[col[d], col[d]], 0.0) * scale)),
                                     int(counts[d])) for d in unknown}


def calibrations(devices: Sequence[DeviceStatus], result: DelayResult | None,
                 known: Mapping[str, tuple[float, float]],
                 clocks: Mapping[str, ClockEstimate], clock_kind: str) -> dict[str, DeviceCal]:
    """The calibration in force per ranging device (measured, from the database, or none)."""
    out = {}
    measured = {d.device: d for d in result.delays} if result is not None else {}
    for dev in devices:
        if not dev.ranges:
            continue
        c = clocks.get(dev.id)
        ppm = None if c is None else c.clock_ppm
        if dev.id in measured and not measured[dev.id].reference and measured[dev.id].identifiable:
            m = measured[dev.id]
            out[dev.id] = DeviceCal(dev.id, m.delay_ns, m.std_ns, "measured", ppm, clock_kind)
        elif dev.id in known:
            delay, std = known[dev.id]
            out[dev.id] = DeviceCal(dev.id, delay, std, "database", ppm, clock_kind)
        else:
            out[dev.id] = DeviceCal(dev.id, 0.0, float("nan"), "none", ppm, clock_kind)
    return out


def save(store, devices: Sequence[DeviceStatus], cals: Mapping[str, DeviceCal],
         clocks: Mapping[str, ClockEstimate], *, clock_kind: str, clock_reference: str,
         site: str, session: int | None, temperature_c: Mapping[str, float] | None = None) -> int:
    """Store measured delays (with a4 = 0: absorbed), and every clock offset; returns records."""
    n = 0
    when = time.time()
    for dev in devices:
        if not dev.usb or not dev.eui64:
            continue
        cal = cals.get(dev.id)
        if cal is not None and cal.source == "measured":
            std = cal.std_ns if math.isfinite(cal.std_ns) else None
            store.record_hw_delay(dev.eui64, dev.uwb_config, cal.delay_ns, std,
                                  method="wizard pairs (eq. 9-12)", site=site, session=session,
                                  measured_at=when)
            # eq. 8's global shift is carried by the delays (see docs/device-calibration.md).
            store.record_bias(dev.eui64, dev.uwb_config, 0.0, method="absorbed by hw delay",
                              site=site, session=session, measured_at=when)
            n += 2
        c = clocks.get(dev.id)
        if c is not None and dev.id != clock_reference:
            temp = None if temperature_c is None else temperature_c.get(dev.id)
            store.record_clock_offset(dev.eui64, c.clock_ppm, c.std_ppm if c.std_ppm > 0 else None,
                                      kind=clock_kind,
                                      reference=clock_reference if clock_kind == "relative"
                                      else f"reference clock on {clock_reference}",
                                      temperature_c=temp, measured_at=when, site=site,
                                      session=session, method="exchange clock ratio (eq. 5)")
            n += 1
    return n


def device_record(cal: DeviceCal, channel: int, prf_mhz: int, shape) -> P.CalibrationRecord:
    """The calibration record a device keeps in its memory for one configuration."""
    ticks = int(antenna_delay_ticks(cal.delay_ns, DEFAULT_ANTENNA_DELAY_TICKS))
    return P.CalibrationRecord(channel=channel, prf_mhz=prf_mhz,
                               clock_ppm=float(cal.clock_ppm or 0.0), hw_delay_ns=float(cal.delay_ns),
                               a1=float(shape.a1), a2=float(shape.a2), a3=float(shape.a3), a4=0.0,
                               antenna_delay_ticks=max(0, min(0xFFFF, ticks)),
                               calibrated_at=int(time.time()))
