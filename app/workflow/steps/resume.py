"""Resume a commissioning: what the steps wrote to the database, and reading it back.

The run's state document (devices, calibrations in force, the delays known before the run,
the survey and solve summaries, the step reached) is saved whenever a step finishes; the
recording itself is kept as items, one per finished piece (app.store.progress):

* ``pair`` A-B: one hardware-delay pair (laser reading, its ranges and RX levels);
* ``stop`` T@k: the topology exchanges collected since the previous stop, up to the end of
  this one (so the anchor-to-anchor ranges in between are kept too);
* ``clocks``: the clock offsets measured at the end of the topology discovery.

A resumed run records only what has no item yet, and reads the rest back.
"""

from __future__ import annotations

import logging
import math
from dataclasses import asdict
from typing import Any

import numpy as np

from app.core.site.flow import DeviceCal, DeviceStatus, PageId
from app.workflow.collect import Exchanges
from app.workflow.devicecal import ClockEstimate, PairRecording

log = logging.getLogger(__name__)

_EX_ARRAYS = ("a", "b", "time_s", "range_m", "rssi_dbm", "ppm", "stop", "ds")


def _num(v: float | None) -> float | None:
    return None if v is None or not math.isfinite(v) else float(v)


def _nan(v) -> float:
    return float("nan") if v is None else float(v)


def exchanges_slice(ex: Exchanges, start: int, stop: int | None = None) -> Exchanges:
    """Rows ``start:stop`` of a snapshot (same ids and stops)."""
    cols = {k: np.asarray(getattr(ex, k))[start:stop] for k in _EX_ARRAYS}
    return Exchanges(ids=ex.ids, stops=ex.stops, **cols)


class RunProgress:
    """One commissioning run in the database: where it is, and what it finished.

    Parameters
    ----------
    store : the CalibrationStore. run_id : the run (``store.begin_run``).
    resumed : True when the run existed before (a resumed run).
    """

    def __init__(self, store, run_id: int, resumed: bool = False, defer=None) -> None:
        self.store = store
        #: How writes are done: at once (headless) or queued to a worker (the wizard).
        self.defer = defer or (lambda fn, *a, **kw: fn(*a, **kw))
        self.run_id = int(run_id)
        self.resumed = resumed
        rec = store.run(run_id)
        self.state: dict = dict(rec.state)
        self.step = PageId(rec.step) if rec.step in PageId._value2member_map_ else PageId.WELCOME

    @classmethod
    def open(cls, store, kind: str, site: str, out_dir: str = "", *, fresh: bool = False,
             defer=None) -> "RunProgress":
        """The unfinished run with this key (resumed), or a new one."""
        rec = None if fresh else store.find_run(kind, site, out_dir)
        if rec is not None:
            store.mark_resumed(rec.id)
            return cls(store, rec.id, resumed=True, defer=defer)
        return cls(store, store.begin_run(kind, site, out_dir), defer=defer)

    # --- state -----------------------------------------------------------------------------
    def save_state(self, ctx, step: PageId) -> None:
        """The step reached and the session's state (called when a step finishes)."""
        s = ctx.session
        self.step = max(self.step, PageId(step))
        self.state.update({
            "devices": [asdict(d) for d in s.devices],
            "calibrations": {k: {**asdict(c), "std_ns": _num(c.std_ns)}
                             for k, c in s.calibrations.items()},
            "accept_uncalibrated": s.accept_uncalibrated,
            "survey": None if s.survey is None else asdict(s.survey),
            "result": None if s.result is None else {
                **asdict(s.result), "worst_sigma3_m": _num(s.result.worst_sigma3_m)},
            "exported": list(s.exported),
        })
        self.defer(self.store.save_run_state, self.run_id, int(self.step), dict(self.state))

    def remember(self, **values: Any) -> None:
        """Keep more of the state (JSON values), written with the next save."""
        self.state.update(values)
        self.defer(self.store.save_run_state, self.run_id, int(self.step), dict(self.state))

    def devices(self) -> tuple[DeviceStatus, ...]:
        return tuple(DeviceStatus(**d) for d in self.state.get("devices", ()))

    def calibrations(self) -> dict[str, DeviceCal]:
        out = {}
        for k, c in self.state.get("calibrations", {}).items():
            out[k] = DeviceCal(**{**c, "std_ns": _nan(c.get("std_ns"))})
        return out

    def known(self) -> dict[str, tuple[float, float]] | None:
        """The delays the database knew when the run began {id: (delay, std)}, or None."""
        known = self.state.get("known")
        if known is None:
            return None
        return {k: (float(v[0]), _nan(v[1])) for k, v in known.items()}

    def finish(self) -> None:
        self.defer(self.store.finish_run, self.run_id)

    # --- pairs -------------------------------------------------------------------------------
    def put_pair(self, rec: PairRecording) -> None:
        self.defer(self.store.put_item, self.run_id, "pair", f"{rec.a}-{rec.b}",
                            {"a": rec.a, "b": rec.b, "true_m": rec.true_m},
                            {"measured_m": rec.measured_m, "rssi_dbm": rec.rssi_dbm})

    def pairs(self) -> list[PairRecording]:
        return [PairRecording(it.meta["a"], it.meta["b"], float(it.meta["true_m"]),
                              it.arrays["measured_m"], it.arrays["rssi_dbm"])
                for it in self.store.items(self.run_id, "pair")]

    # --- tag stops ---------------------------------------------------------------------------
    def put_stop(self, name: str, index: int, chunk: Exchanges) -> None:
        self.defer(self.store.put_item, self.run_id, "stop", name,
                            {"index": int(index), "ids": list(chunk.ids), "stops": list(chunk.stops)},
                            {k: getattr(chunk, k) for k in _EX_ARRAYS})

    def stops(self) -> list[tuple[str, int, Exchanges]]:
        """[(stop name, stop index in the site, exchanges)] in recording order."""
        out = []
        for it in self.store.items(self.run_id, "stop"):
            ex = Exchanges(ids=tuple(it.meta["ids"]), stops=tuple(it.meta["stops"]),
                           **{k: it.arrays[k] for k in _EX_ARRAYS})
            out.append((it.name, int(it.meta["index"]), ex))
        return out

    # --- clocks --------------------------------------------------------------------------------
    def put_clocks(self, clocks: dict[str, ClockEstimate], reference: str, kind: str) -> None:
        self.defer(self.store.put_item, self.run_id, "clocks", "clocks",
                            {"reference": reference, "kind": kind,
                             "clocks": {k: asdict(c) for k, c in clocks.items()}})

    def clocks(self) -> tuple[dict[str, ClockEstimate], str, str] | None:
        items = self.store.items(self.run_id, "clocks")
        if not items:
            return None
        m = items[0].meta
        return ({k: ClockEstimate(**v) for k, v in m["clocks"].items()}, m["reference"], m["kind"])

    def summary(self) -> str:
        """One line: what a resumed run already has."""
        n_pairs = len(self.store.items(self.run_id, "pair"))
        n_stops = len(self.store.items(self.run_id, "stop"))
        return (f"step {self.step.name.lower().replace('_', ' ')} reached, {n_pairs} pair(s) and "
                f"{n_stops} tag stop(s) recorded")
