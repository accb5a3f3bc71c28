"""Exchanges as they arrive, kept in numpy buffers with their DS-TWR range and tag stop.

The recorder journals every report; the collector keeps what the calibration and the
topology need: one row per exchange (the responder's report, which has all six timestamps),
its DS-TWR range (paper eq. 2), the responder's clock rate relative to the initiator's
(eq. 5), the RX level, the host time it arrived and, for exchanges with the tag, the tag
stop it was recorded at. Exchanges whose responder is not on USB are kept from the
initiator's report (its clock-corrected SS-TWR range, eq. 7), its own or relayed over the air
by a gateway (an overheard Final), since no other report exists.
"""

from __future__ import annotations

import threading
from operator import itemgetter
from dataclasses import dataclass
from typing import Iterable, Mapping

import numpy as np

from app.core.ranging.exchange import TIMESTAMP_FIELDS
from app.core.ranging.twr import ranges_from_stamps

_STAMPS = itemgetter(*TIMESTAMP_FIELDS)

#: Arrays kept per exchange (all (n,)).
_FIELDS = ("a", "b", "time_s", "range_m", "rssi_dbm", "ppm", "stop", "ds")


@dataclass(frozen=True, eq=False)
class Exchanges:
    """A snapshot of collected exchanges (read-only arrays, all shape (n,)).

    ids : device ids; a, b : int indices into ``ids`` of initiator and responder.
    time_s : when the device measured it, on the host's monotonic clock [s] (the recorder's
    ``measured_s``, from the device's heartbeats; the receive time when unknown). range_m : DS-TWR range (eq. 2), or the
    initiator's SS-TWR (eq. 7) where ``ds`` is False. rssi_dbm : RX level of the reporter.
    ppm : responder clock rate relative to the initiator's [ppm] (NaN unknown).
    stop : index into ``stops`` of the tag stop the exchange belongs to, -1 for none.
    """

    ids: tuple[str, ...]
    stops: tuple[str, ...]
    a: np.ndarray
    b: np.ndarray
    time_s: np.ndarray
    range_m: np.ndarray
    rssi_dbm: np.ndarray
    ppm: np.ndarray
    stop: np.ndarray
    ds: np.ndarray

    def __len__(self) -> int:
        return int(self.a.size)

    def subset(self, rows: np.ndarray) -> "Exchanges":
        """The exchanges where ``rows`` (a bool mask or indices) selects them; ids and stops
        unchanged."""
        return Exchanges(self.ids, self.stops, self.a[rows], self.b[rows], self.time_s[rows],
                         self.range_m[rows], self.rssi_dbm[rows], self.ppm[rows],
                         self.stop[rows], self.ds[rows])

    def between(self, x: str, y: str) -> np.ndarray:
        """(n,) bool: exchanges between devices x and y, either direction."""
        if x not in self.ids or y not in self.ids:
            return np.zeros(len(self), dtype=bool)
        i, j = self.ids.index(x), self.ids.index(y)
        return ((self.a == i) & (self.b == j)) | ((self.a == j) & (self.b == i))


class Collector:
    """Accumulates exchange rows (as ``app.link.recorder.exchange_row`` makes them).

    Parameters
    ----------
    usb_ids : devices whose own reports arrive (their responder reports are used).
    tag_ids : physical tags; their exchanges are labelled with the active tag stop.
    settle_s : exchanges with a tag in the first ``settle_s`` of a stop are not labelled
        (the tag may still be on its way, and reports in flight predate the stop).

    Thread-safe: rows may be added from one thread while another takes snapshots.
    """

    def __init__(self, usb_ids: Iterable[str], tag_ids: Iterable[str] = (), settle_s: float = 0.3):
        self.usb = frozenset(usb_ids)
        self.tags = frozenset(tag_ids)
        self.settle_s = float(settle_s)
        self._ids: dict[str, int] = {}
        self._stops: dict[str, int] = {}
        self._windows: list[tuple[float, float, int]] = []  # (start, end, stop index)
        self._parts: dict[str, list[np.ndarray]] = {k: [] for k in _FIELDS}
        self._n = 0
        self._lock = threading.Lock()
        self._snapshot: Exchanges | None = None

    # --- tag stops -----------------------------------------------------------------------
    def begin_stop(self, stop_id: str, t: float) -> None:
        """The tag is at ``stop_id`` from host time ``t`` [s, monotonic]."""
        with self._lock:
            self.end_stop(t, _locked=True)
            k = self._stops.setdefault(stop_id, len(self._stops))
            self._windows.append((t + self.settle_s, float("inf"), k))

    def end_stop(self, t: float, _locked: bool = False) -> None:
        """The tag leaves its stop at host time ``t``."""
        if not _locked:
            with self._lock:
                return self.end_stop(t, _locked=True)
        if self._windows and self._windows[-1][1] == float("inf"):
            s, _, k = self._windows[-1]
            self._windows[-1] = (s, t, k)

    def _stop_of(self, t: np.ndarray) -> np.ndarray:
        out = np.full(t.size, -1, dtype=np.int32)
        for start, end, k in self._windows:
            out[(t >= start) & (t <= end)] = k
        return out

    # --- adding ------------------------------------------------------------------------
    def _index(self, name: str) -> int:
        return self._ids.setdefault(name, len(self._ids))

    def add(self, rows: Iterable[Mapping], t0: float = 0.0) -> int:
        """Add recorder rows; ``t0`` is added to their ``time_s`` (the recorder's start time).

        Returns the number of exchanges kept.
        """
        full, half = [], []
        stamps_of = _STAMPS
        for r in rows:
            side = r.get("side")
            if side == "responder":
                try:
                    st = stamps_of(r)
                except KeyError:
                    continue
                if None not in st:
                    full.append((r, st))
            elif side == "initiator" and r.get("responder") not in self.usb:
                # The initiator's own report or one a gateway relayed (over_air): its eq. 7
                # range. Without the responder's clock factor (the pair's first exchange) the
                # range is eq. 1, off by c D_B ppm / 2 (metres): not kept.
                rng = r.get("range_m")
                if rng is not None and rng == rng and r.get("reported_ppm") is not None:
                    half.append(r)
        if not full and not half:
            return 0
        with self._lock:
            parts = []
            if full:
                st = np.array([x[1] for x in full], dtype=np.int64)
                tw = ranges_from_stamps({k: st[:, i] for i, k in enumerate(TIMESTAMP_FIELDS)}, 40)
                parts.append(([x[0] for x in full], tw.ds_twr_m, tw.responder_ppm, True))
            if half:
                ppm = np.array([_num(r.get("reported_ppm")) for r in half])
                parts.append((half, np.array([float(r["range_m"]) for r in half]), ppm, False))
            for rs, rng, ppm, ds in parts:
                self._append(rs, rng, ppm, ds, t0)
            self._snapshot = None
            return sum(len(p[0]) for p in parts)

    def _append(self, rs: list, rng, ppm, ds: bool, t0: float) -> None:
        n = len(rs)
        ids = self._ids
        a = np.empty(n, dtype=np.int32)
        b = np.empty(n, dtype=np.int32)
        t = np.empty(n)
        rssi = np.empty(n)
        for k, r in enumerate(rs):
            x, y = r["initiator"], r["responder"]
            a[k] = ids[x] if x in ids else ids.setdefault(x, len(ids))
            b[k] = ids[y] if y in ids else ids.setdefault(y, len(ids))
            m = r.get("measured_s")
            t[k] = r["time_s"] if m is None else m
            q = r.get("rssi_dbm")
            rssi[k] = q if q is not None else np.nan
        t += t0
        stop = self._stop_of(t)
        if self._windows:
            tag = np.array([i in self.tags for i in ids], dtype=bool)
            stop[~(tag[a] | tag[b])] = -1
        for k, v in zip(_FIELDS, (a, b, t, np.asarray(rng, dtype=float), rssi,
                                  np.asarray(ppm, dtype=float), stop, np.full(n, ds, dtype=bool))):
            self._parts[k].append(v)
        self._n += n

    def add_exchanges(self, ex: Exchanges) -> int:
        """Add exchanges collected before (a resumed run), keeping their tag-stop labels.

        Device and stop names are mapped onto this collector's own indices; the stop windows
        are not touched (the rows carry their stop already). Returns the rows added.
        """
        n = len(ex)
        if not n:
            return 0
        with self._lock:
            ids = np.array([self._index(d) for d in ex.ids], dtype=np.int32)
            stops = np.array([self._stops.setdefault(s, len(self._stops)) for s in ex.stops]
                             + [-1], dtype=np.int32)
            cols = {"a": ids[ex.a], "b": ids[ex.b], "stop": stops[ex.stop],
                    "time_s": np.asarray(ex.time_s, dtype=float),
                    "range_m": np.asarray(ex.range_m, dtype=float),
                    "rssi_dbm": np.asarray(ex.rssi_dbm, dtype=float),
                    "ppm": np.asarray(ex.ppm, dtype=float), "ds": np.asarray(ex.ds, dtype=bool)}
            for k in _FIELDS:
                self._parts[k].append(np.array(cols[k]))
            self._n += n
            self._snapshot = None
        return n

    def clear(self) -> None:
        """Forget every exchange and stop (a new phase of the commissioning)."""
        with self._lock:
            self._parts = {k: [] for k in _FIELDS}
            self._n = 0
            self._windows = []
            self._stops = {}
            self._snapshot = None

    def __len__(self) -> int:
        return self._n

    # --- reading -------------------------------------------------------------------------
    def snapshot(self) -> Exchanges:
        """Everything collected so far, as read-only arrays (cheap when nothing changed)."""
        with self._lock:
            if self._snapshot is None:
                cols = {}
                for k in _FIELDS:
                    parts = self._parts[k]
                    if len(parts) > 1:
                        self._parts[k] = parts = [np.concatenate(parts)]
                    v = parts[0] if parts else np.empty(0, dtype=float)
                    v = v.copy()
                    v.flags.writeable = False
                    cols[k] = v
                if not self._parts["a"]:
                    cols["a"] = cols["b"] = np.empty(0, dtype=np.int32)
                    cols["stop"] = np.empty(0, dtype=np.int32)
                    cols["ds"] = np.empty(0, dtype=bool)
                self._snapshot = Exchanges(ids=tuple(self._ids), stops=tuple(self._stops), **cols)
            return self._snapshot


def _num(v) -> float:
    if v is None:
        return float("nan")
    try:
        return float(v)
    except (TypeError, ValueError):
        return float("nan")
