"""Per-device hardware delays from pairs at laser-measured distances (paper eq. 9-12).

Model of one pair (a, b) at true distance d: measured - d - shape(rssi) = c (X_a + X_b) / 2,
X = X_T + X_R the device's delay beyond its configured antenna delay (eq. 11; DS-TWR's
eq. 12 reduces to the same because R_A + D_A = R_B + D_B up to the clock ratio). The shape
a1 tanh(a2 (rssi + a3)) is removed first when the RX level is known, so the delays absorb
eq. 8's global shift a4.

Identifiability: each connected component of the pair graph needs an odd cycle (then every
delay follows) or a device of known delay (a reference). A bipartite component without one
leaves a common value undetermined: +x on one side and -x on the other fit equally well.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass
from typing import Callable, Mapping, Sequence

import numpy as np

from app.core.ranging.bias import shape_m
from app.core.ranging.constants import DEFAULT_ANTENNA_DELAY_TICKS, SPEED_OF_LIGHT_AIR_M_S, TICK_S
from app.core.ranging.defaults import BiasCoefficients
from app.errors import CalibrationError, InputError

log = logging.getLogger(__name__)

ANTENNA_DELAY_SPLITS = ("both", "total")
#: Largest |measured - true| a pair row may have [m]: a delay of +-33 ns, ten times any
#: DW1000 board's; beyond it the row is a typing or unit error, refused.
MAX_RANGE_ERROR_M = 10.0
#: Longest laser distance of a pair [m] (DW1000 ranges reach a few hundred metres).
MAX_PAIR_DISTANCE_M = 1000.0
#: A row farther than this many robust sigmas (1.4826 MAD) from its pair's median ...
ROW_OUTLIER_SIGMA = 6.0
#: ... and farther than this [m] is left out of its pair and named (needs >= 3 rows).
ROW_OUTLIER_FLOOR_M = 0.25
#: The antenna-delay register is 16 bits.
MAX_ANTENNA_DELAY_TICKS = 0xFFFF


@dataclass(frozen=True)
class DeviceDelay:
    """A device's delay X = X_T + X_R [ns] with its standard deviation (NaN: not identifiable)."""

    device: str
    delay_ns: float
    std_ns: float
    n_partners: int
    reference: bool
    identifiable: bool


@dataclass(frozen=True)
class PairCheck:
    """One pair at one laser distance: its rows averaged, and how well the delays explain it.

    measured_m: mean measured range; scatter_m: standard deviation of its rows (NaN for
    one row); residual_m: mean (measured - true - shape) minus c (X_a + X_b) / 2;
    normalised: residual over its standard deviation (NaN when no other pair can check it);
    expected_true_m: the laser distance the delays would predict; flagged: the residual
    says the laser distance is probably wrong (the pair is then left out of the fit).
    """

    a: str
    b: str
    true_m: float
    measured_m: float
    n: int
    scatter_m: float
    residual_m: float
    normalised: float
    expected_true_m: float
    flagged: bool
    rows: tuple[int, ...]


@dataclass(frozen=True)
class DelayResult:
    """Result of :func:`estimate_delays`; covariance_ns2 (k, k) in the order of ``devices``."""

    delays: tuple[DeviceDelay, ...]
    pairs: tuple[PairCheck, ...]
    devices: tuple[str, ...]
    covariance_ns2: np.ndarray
    chi2: float
    dof: int
    success: bool
    message: str
    warnings: tuple[str, ...]

    @property
    def flagged(self) -> tuple[PairCheck, ...]:
        """Pairs whose laser distance was probably mistyped."""
        return tuple(p for p in self.pairs if p.flagged)

    def delay_of(self, device: str) -> DeviceDelay:
        """The entry of one device."""
        return self.delays[self.devices.index(device)]


def antenna_delay_ticks(delay_ns, base_ticks: float = DEFAULT_ANTENNA_DELAY_TICKS,
                        split: str = "both") -> np.ndarray:
    """Antenna-delay register value that absorbs a delay X beyond ``base_ticks``.

    The DW1000 adds TX_ANTD to every TX stamp and subtracts RX_ANTD from every RX stamp, so
    X shrinks by TX_ANTD + RX_ANTD. ``split="both"``: one value written to both registers
    (Decawave's examples), base + X / (2 tick); ``"total"``: the value is TX_ANTD + RX_ANTD,
    base + X / tick. NaN where the delay is NaN.
    """
    if split not in ANTENNA_DELAY_SPLITS:
        raise InputError(f"antenna delay split must be 'both' or 'total', not {split!r}")
    if not (math.isfinite(base_ticks) and 0 <= base_ticks <= MAX_ANTENNA_DELAY_TICKS):
        raise InputError(f"antenna delay base {base_ticks:g}: the register holds 0 ... "
                         f"{MAX_ANTENNA_DELAY_TICKS}")
    x_ticks = np.asarray(delay_ns, dtype=float) * 1e-9 / TICK_S
    return np.round(base_ticks + (x_ticks / 2.0 if split == "both" else x_ticks))


def check_register(ticks, devices: Sequence[str]) -> None:
    """InputError naming the first device whose register value is outside 0 ... 65535."""
    t = np.asarray(ticks, dtype=float)
    bad = np.isfinite(t) & ((t < 0) | (t > MAX_ANTENNA_DELAY_TICKS))
    if bad.any():
        i = int(np.argmax(bad))
        raise InputError(f"device {devices[i]}: antenna delay {t[i]:.6g} ticks is outside the "
                         f"16-bit register (0 ... {MAX_ANTENNA_DELAY_TICKS}); the pairs are wrong")


def _components(devices: Sequence[str], edges: Sequence[tuple[str, str]]):
    """Connected components as (members, bipartite) in order of first appearance."""
    adj: dict[str, set[str]] = {d: set() for d in devices}
    order = {d: i for i, d in enumerate(devices)}
    for a, b in edges:
        adj[a].add(b)
        adj[b].add(a)
    colour: dict[str, int] = {}
    out = []
    for start in devices:
        if start in colour:
            continue
        colour[start] = 0
        members, bipartite, queue = [start], True, deque([start])
        while queue:
            u = queue.popleft()
            for v in adj[u]:
                if v not in colour:
                    colour[v] = 1 - colour[u]
                    members.append(v)
                    queue.append(v)
                elif colour[v] == colour[u]:
                    bipartite = False
        members.sort(key=order.__getitem__)
        out.append((members, bipartite, {m: colour[m] for m in members}))
    return out


def _unidentifiable(devices, edges, refs) -> list[tuple[list[str], dict]]:
    return [(m, col) for m, bip, col in _components(devices, edges)
            if bip and not any(x in refs for x in m)]


def _describe(members: list[str], colour: dict) -> str:
    side0 = [m for m in members if colour[m] == 0]
    side1 = [m for m in members if colour[m] == 1]
    if not side1:
        return f"{', '.join(side0)} (no pair)"
    return (f"{', '.join(side0)} | {', '.join(side1)}: every pair joins the two sides, so a "
            "delay added to one side and taken from the other fits equally well")


def check_pair_row(measured_m: float, true_m: float, where: str) -> None:
    """InputError unless a pair row is physically possible (see :data:`MAX_RANGE_ERROR_M`)."""
    if not 0 < true_m <= MAX_PAIR_DISTANCE_M:
        raise InputError(f"{where}: true_m {true_m:g} is outside 0 ... {MAX_PAIR_DISTANCE_M:g} m")
    if not abs(measured_m - true_m) <= MAX_RANGE_ERROR_M:
        raise InputError(f"{where}: measured_m {measured_m:.6g} is {measured_m - true_m:+.4g} m "
                         f"from true_m {true_m:g}, beyond the +-{MAX_RANGE_ERROR_M:g} m any "
                         "hardware delay explains (a typing or unit error?)")


def _split_row_outliers(rows: list[int], y: np.ndarray) -> tuple[list[int], list[int]]:
    """(kept, dropped) rows of one pair: a row far from the pair's median is dropped."""
    if len(rows) < 3:
        return rows, []
    v = y[rows]
    med = float(np.median(v))
    mad = 1.4826 * float(np.median(np.abs(v - med)))
    limit = max(ROW_OUTLIER_SIGMA * mad, ROW_OUTLIER_FLOOR_M)
    keep = np.abs(v - med) <= limit
    return [r for r, k in zip(rows, keep) if k], [r for r, k in zip(rows, keep) if not k]


def _group(a, b, true_m) -> dict[tuple, list[int]]:
    groups: dict[tuple, list[int]] = {}
    for i, (x, y, t) in enumerate(zip(a, b, true_m)):
        key = (min(x, y), max(x, y), round(float(t), 4))
        groups.setdefault(key, []).append(i)
    return groups


def estimate_delays(
    a: Sequence[str],
    b: Sequence[str],
    measured_m,
    true_m,
    *,
    rssi_dbm=None,
    shape: BiasCoefficients | None = None,
    references: Mapping[str, float] | None = None,
    speed_of_light: float = SPEED_OF_LIGHT_AIR_M_S,
    sigma_m: float = 0.03,
    model_sigma_m: float = 0.005,
    flag_sigma: float = 4.0,
    readmit_sigma: float = 2.5,
    partial: bool = False,
    progress: Callable[[float], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> DelayResult:
    """Least-squares hardware delays of every device from DS-TWR pairs at known distances.

    Parameters
    ----------
    a, b : (n,) device ids of each row.
    measured_m, true_m : (n,) measured range and laser distance [m].
    rssi_dbm : (n,) RX level; with ``shape`` its bias shape a1..a3 is removed first.
    references : device id -> known delay [ns]; makes a bipartite component identifiable.
    sigma_m : scatter of one row when no pair has repeated rows to measure it.
    model_sigma_m : per-pair error that averaging cannot remove (laser, antenna
        orientation, bias shape) [m], added to each pair mean's variance.
    flag_sigma : a pair whose normalised residual exceeds this is flagged and left out;
        a flagged pair whose prediction error falls below ``readmit_sigma`` returns.
    partial : give the identifiable devices and NaN for the rest (warning) instead of an
        error for a disconnected graph or a bipartite component.

    Rows of one pair at one distance are averaged and weighted by their scatter (each
    pair's variance is shrunk towards the pooled one, two degrees of freedom of prior).
    """
    ids_a = [str(x) for x in a]
    ids_b = [str(x) for x in b]
    meas = np.asarray(measured_m, dtype=float)
    true = np.asarray(true_m, dtype=float)
    n = len(ids_a)
    if not (len(ids_b) == n == len(meas) == len(true)):
        raise InputError("pairs: a, b, measured_m and true_m must have the same length")
    if n == 0:
        raise InputError("no pairs given")
    for i in range(n):
        if ids_a[i] == ids_b[i]:
            raise InputError(f"row {i + 1}: device {ids_a[i]} paired with itself")
        if not (np.isfinite(meas[i]) and np.isfinite(true[i]) and true[i] > 0 and meas[i] > 0):
            raise InputError(f"row {i + 1}: measured and true distances must be finite and > 0")
        check_pair_row(meas[i], true[i], f"row {i + 1}")
    refs = {str(k): float(v) for k, v in (references or {}).items()}
    devices = list(dict.fromkeys(ids_a + ids_b))
    for r in refs:
        if r not in devices:
            raise InputError(f"reference device {r} is in no pair (devices: {', '.join(devices)})")
    if len(devices) < 3 and not refs:
        raise InputError(
            f"only {len(devices)} devices ({', '.join(devices)}): at least three devices in an "
            "odd cycle of pairs (A-B, B-C, C-A) are needed, or a reference device of known delay "
            "(--reference ID=NS)")
    y = meas - true
    if rssi_dbm is not None and shape is not None:
        y = y - shape_m(rssi_dbm, shape)

    groups = _group(ids_a, ids_b, true)
    keys = list(groups)
    warnings: list[str] = []
    for k in keys:
        kept, dropped = _split_row_outliers(groups[k], y)
        groups[k] = kept
        for i in dropped:
            warnings.append(f"row {i + 1}: {k[0]}-{k[1]} at {k[2]:g} m measured {meas[i]:.4g} m, "
                            f"{y[i] - float(np.median(y[kept])):+.3g} m from the pair's other "
                            "rows; left out of the fit")
    comps = _components(devices, [(k[0], k[1]) for k in keys])
    if len(comps) > 1:
        text = "; ".join("{" + ", ".join(m) + "}" for m, _, _ in comps)
        msg = f"the pairs form {len(comps)} separate groups of devices: {text} (a mistyped device id?)"
        if not partial:
            raise InputError(msg + "; pair them up or use --partial")
        warnings.append(msg)
    bad = _unidentifiable(devices, [(k[0], k[1]) for k in keys], refs)
    lost: set[str] = set()
    for members, colour in bad:
        msg = f"delays of {_describe(members, colour)}: add a pair that closes an odd cycle " \
              "(three devices ranging to each other) or give one of them as --reference"
        if not partial:
            raise CalibrationError(f"not identifiable: {msg}")
        warnings.append(f"not identifiable, left empty: {msg}")
        lost.update(members)

    # Per-group statistics [m].
    gn = np.array([len(groups[k]) for k in keys])
    gy = np.array([y[groups[k]].mean() for k in keys])
    gmeas = np.array([meas[groups[k]].mean() for k in keys])
    gs = np.array([y[groups[k]].std(ddof=1) if len(groups[k]) > 1 else np.nan for k in keys])
    rep = gn > 1
    pooled = float(np.sqrt(np.sum((gn[rep] - 1) * gs[rep] ** 2) / np.sum(gn[rep] - 1))) \
        if rep.any() else float(sigma_m)
    prior = 2.0
    s2 = np.where(rep, ((gn - 1) * np.nan_to_num(gs) ** 2 + prior * pooled**2) / (gn - 1 + prior),
                  pooled**2)
    var_m2 = np.maximum(s2 / gn + model_sigma_m**2, 1e-12)  # identical rows, no model error

    unknown = [d for d in devices if d not in refs and d not in lost]
    col = {d: j for j, d in enumerate(unknown)}
    to_ns = 1e9 / speed_of_light
    usable = np.array([k[0] not in lost for k in keys])
    A = np.zeros((len(keys), len(unknown)))
    z = gy * to_ns  # pair mean in ns of (X_a + X_b) / 2
    for g, (x, w, _) in enumerate(keys):
        for d in (x, w):
            if d in col:
                A[g, col[d]] += 0.5
            elif d in refs:
                z[g] -= 0.5 * refs[d]
    var_ns2 = var_m2 * to_ns**2
    active = usable.copy()
    flagged = np.zeros(len(keys), dtype=bool)

    def solve(act):
        sw = 1.0 / np.sqrt(var_ns2[act])
        Aw = A[act] * sw[:, None]
        P = np.linalg.pinv(Aw.T @ Aw)
        x = P @ (Aw.T @ (z[act] * sw))
        return x, P

    x = np.zeros(len(unknown))
    P = np.zeros((len(unknown), len(unknown)))
    for it in range(len(keys) + 1):
        if should_stop is not None and should_stop():
            break
        if len(unknown):
            x, P = solve(active)
        r = z - A @ x
        lev = np.einsum("ij,jk,ik->i", A, P, A) / var_ns2
        norm = np.full(len(keys), np.nan)
        testable = active & (1.0 - lev > 1e-6)
        norm[testable] = r[testable] / np.sqrt(var_ns2[testable] * (1.0 - lev[testable]))
        pred = flagged & usable
        norm[pred] = r[pred] / np.sqrt(var_ns2[pred] * (1.0 + lev[pred]))
        changed = False
        back = np.where(pred & (np.abs(norm) < readmit_sigma))[0]
        if len(back):
            g = back[np.argmin(np.abs(norm[back]))]
            flagged[g], active[g], changed = False, True, True
        else:
            cand = np.where(testable & (np.abs(norm) > flag_sigma))[0]
            for g in cand[np.argsort(-np.abs(norm[cand]))]:
                trial = active.copy()
                trial[g] = False
                kept = [(keys[i][0], keys[i][1]) for i in np.where(trial)[0]]
                keep_devs = [d for d in devices if d not in lost]
                if (len(_components(keep_devs, kept)) == len(_components(keep_devs, [
                        (keys[i][0], keys[i][1]) for i in np.where(active)[0]]))
                        and not _unidentifiable(keep_devs, kept, refs)):
                    flagged[g], active[g], changed = True, False, True
                    break
        if progress is not None:
            progress(min(1.0, (it + 1) / (len(keys) + 1)))
        if not changed:
            break

    dof = int(active.sum() - len(unknown))
    chi2 = float(np.sum(r[active] ** 2 / var_ns2[active])) if len(unknown) else 0.0
    scale = chi2 / dof if dof > 0 and chi2 > dof else 1.0
    cov = P * scale
    partners: dict[str, set[str]] = {d: set() for d in devices}
    for g in np.where(active)[0]:
        partners[keys[g][0]].add(keys[g][1])
        partners[keys[g][1]].add(keys[g][0])
    delays = []
    for d in devices:
        if d in refs:
            delays.append(DeviceDelay(d, refs[d], 0.0, len(partners[d]), True, True))
        elif d in col:
            j = col[d]
            delays.append(DeviceDelay(d, float(x[j]), float(np.sqrt(max(cov[j, j], 0.0))),
                                      len(partners[d]), False, True))
        else:
            delays.append(DeviceDelay(d, float("nan"), float("nan"), len(partners[d]), False, False))
    full_cov = np.full((len(devices), len(devices)), np.nan)
    idx = [devices.index(d) for d in unknown]
    full_cov[np.ix_(idx, idx)] = cov
    for d in refs:
        full_cov[devices.index(d), devices.index(d)] = 0.0

    pairs = []
    for g, k in enumerate(keys):
        resid_m = float(r[g] / to_ns) if usable[g] else float("nan")
        pairs.append(PairCheck(k[0], k[1], float(true[groups[k][0]]), float(gmeas[g]), int(gn[g]),
                               float(gs[g]) if rep[g] else float("nan"), resid_m,
                               float(norm[g]), float(true[groups[k][0]]) + resid_m,
                               bool(flagged[g]), tuple(groups[k])))
    for p in pairs:
        if p.flagged:
            warnings.append(
                f"pair {p.a}-{p.b} at {p.true_m:.3f} m: residual {p.residual_m:+.3f} m "
                f"({abs(p.normalised):.1f} sigma); laser distance probably {p.expected_true_m:.3f} m "
                "(mistyped?); left out of the fit")
    msg = (f"{len(unknown)} delays from {int(active.sum())} pair distances, "
           f"chi2 {chi2:.1f} on {dof} degrees of freedom")
    log.info("hardware delays: %s", msg)
    return DelayResult(tuple(delays), tuple(pairs), tuple(devices), full_cov, chi2, dof,
                       True, msg, tuple(warnings))
