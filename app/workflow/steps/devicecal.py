"""Step 2 controller: hardware delays from pairs at a laser-measured distance (paper II-C).

For each planned pair the technician puts the two devices the suggested distance apart
(far enough for the linear regime), reads the laser; only those two devices range until
``pair_exchanges`` exchanges within the guard of the reading came in (or the timeout: with
fewer than :data:`MIN_PAIR_EXCHANGES` the step fails). The second device is mounted back.
After the last pair the delays are fitted (a :class:`Task`) and stored. Devices the database
knows for this configuration are references and skip the step (``recalibrate``: they do not).

A laser reading more than :data:`LASER_QUESTION_FACTOR` times off the suggested distance is
questioned (a typo in metres vs centimetres); ``hands_done(now, value, confirmed=True)``
takes it anyway.
"""

from __future__ import annotations

import math

import numpy as np

from app.core.site.flow import PageId
from app.errors import CalibrationError
from app.workflow import devicecal as dc
from app.workflow import exports
from app.workflow.steps.base import HandsRequest, Step, Task

#: Fewer exchanges than this at the timeout fail the pair.
MIN_PAIR_EXCHANGES = 5
#: A laser reading this many times longer or shorter than the suggested distance is questioned.
LASER_QUESTION_FACTOR = 3.0


def known_delays(ctx) -> dict[str, tuple[float, float]]:
    """Devices the database knows for this configuration: {id: (delay_ns, std_ns)}.

    A stored std of 0.0 stays 0.0; only a missing one is NaN.
    """
    out = {}
    for d in ctx.session.devices:
        if d.ranges and d.usb and d.known_delay:
            cal = ctx.store.current_calibration(d.eui64, ctx.uwb_config).hw_delay
            if cal is not None:
                out[d.id] = (cal.delay_ns, cal.std_ns if cal.std_ns is not None else float("nan"))
    return out


class DeviceCalStep(Step):
    """Pairs, the laser readings, the recording and the fitted delays."""

    page_id = PageId.DEVICE_CAL

    def __init__(self, ctx) -> None:
        super().__init__(ctx)
        self.pairs: list[tuple[str, str]] = []
        self.recorded: list = []
        self.k = 0
        self.known: dict[str, tuple[float, float]] = {}
        self.recording: tuple | None = None  # (a, b, laser_m, since, t0)
        self.distance_m = 25.0
        self.fitting = False
        #: Requests the technician does without the step waiting (mount a device back).
        self.chores: list[HandsRequest] = []

    # --- set-up ------------------------------------------------------------------------------
    def start(self, now: float) -> None:
        if self.started:
            return
        super().start(now)
        self.plan()

    def plan(self, recalibrate: bool | None = None) -> None:
        """(Re)plan the pairs; pairs recorded in this run (or the run resumed) are kept."""
        ctx = self.ctx
        if recalibrate is not None:
            ctx.options = type(ctx.options)(**{**ctx.options.__dict__, "recalibrate": recalibrate})
        cfg = ctx.radio
        if cfg is not None:
            self.distance_m = dc.suggested_pair_distance_m(cfg.prf_mhz, cfg.tx_power_db)
        prog = ctx.progress
        #: a resumed run that had finished this step stored its delays already
        self.saved_before = bool(prog is not None and prog.resumed
                                 and prog.step >= PageId.DEVICE_CAL)
        stored = prog.known() if prog is not None else None
        if stored is not None and not ctx.options.recalibrate:
            self.known = stored  # as it was when the run began, not after its own save
        else:
            self.known = {} if ctx.options.recalibrate else known_delays(ctx)
        if prog is not None:
            prog.remember(known={k: [v[0], None if math.isnan(v[1]) else v[1]]
                                 for k, v in self.known.items()})
        if self.known:
            self.say(f"{', '.join(sorted(self.known))}: hardware delay known from the database for "
                     f"{ctx.uwb_config}; not calibrated again", "info")
        try:
            self.pairs = dc.plan_pairs(ctx.ranging, list(self.known), avoid=ctx.avoid)
        except CalibrationError as exc:
            self.pairs = []
            self.fail(f"cannot plan the pairs: {exc}")
            return
        if not self.pairs:
            self.say(exports.pairs_note(self.pairs), "warning")
        done = {(p.a, p.b): p for p in (prog.pairs() if prog is not None else [])}
        if not self.recorded and done:
            self.recorded = [done[p] for p in self.pairs if p in done]
            self.say(f"{len(self.recorded)} of {len(self.pairs)} pairs recorded before: "
                     "not recorded again")
        have = {(p.a, p.b) for p in self.recorded}
        self.recorded = [p for p in self.recorded if (p.a, p.b) in set(self.pairs)]
        self.k = sum(1 for p in self.pairs if p in have)
        s = ctx.session
        s.calibrations = dc.calibrations(s.devices, None, self.known, {}, "")
        self._next()

    @property
    def todo(self) -> list[tuple[str, str]]:
        have = {(p.a, p.b) for p in self.recorded}
        return [p for p in self.pairs if p not in have]

    @property
    def current(self) -> tuple[str, str] | None:
        todo = self.todo
        return todo[0] if todo else None

    def instruction(self) -> str:
        pair = self.current
        if pair is not None:
            a, b = pair
            return (f"<b>Pair {self.k + 1} of {len(self.pairs)}:</b> put <b>{b}</b> "
                    f"{self.distance_m:g} m from <b>{a}</b>, clear line of sight, antennas facing "
                    "each other. Measure the distance with the laser, type it and press Record.")
        if self.pairs:
            return "All pairs recorded. Mount the devices back in their places."
        return ("Nothing to calibrate: every device is known to the calibration database for this "
                f"configuration ({', '.join(sorted(self.known)) or 'none'}).")

    def _next(self) -> None:
        pair = self.current
        if pair is not None:
            a, b = pair
            self.request = HandsRequest("place_pair", (a, b, self.distance_m),
                                        f"put {b} {self.distance_m:g} m from {a} and read the laser")
            self.progress = (self.k / max(1, len(self.pairs)),
                             f"pair {self.k + 1} of {len(self.pairs)}: {a}-{b}")
            return
        self.ctx.station.set_ranging(None)
        if self.recorded:
            self.fitting = True
            self.progress = (1.0, "fitting the hardware delays ...")
            ctx = self.ctx
            self.task = Task("fit hardware delays", dc.estimate,
                             (list(self.recorded), ctx.bias_shape(),
                              {d: v[0] for d, v in self.known.items()}), {"progress": None})
        else:
            self._fitted(None)

    # --- one pair ----------------------------------------------------------------------------
    def hands_done(self, now: float, value=None, confirmed: bool = False) -> None:
        req = self.request
        if req is None or req.action != "place_pair":
            return
        laser_m = float(value) if value is not None else float("nan")
        if not laser_m > 0:
            self.say("type the laser reading first (metres)", "question")
            return
        ratio = laser_m / self.distance_m
        if not confirmed and not (1 / LASER_QUESTION_FACTOR <= ratio <= LASER_QUESTION_FACTOR):
            self.say(f"the laser reading {laser_m:.3f} m is {ratio:.2g} times the suggested "
                     f"{self.distance_m:g} m: is it in metres? Measure again, or confirm it",
                     "question")
            return
        super().hands_done(now, value)
        a, b, _ = req.args
        self.ctx.station.set_ranging({a, b})
        self.recording = (a, b, laser_m, now + self._settle_s(), now)

    def _settle_s(self) -> float:
        col = getattr(self.ctx.station, "collector", None)
        return float(getattr(col, "settle_s", 0.3))

    def poll(self, now: float, snapshot) -> None:
        if self.recording is None:
            return
        a, b, laser_m, since, t0 = self.recording
        need = self.ctx.options.pair_exchanges
        n = dc.pair_count(snapshot, a, b, since, laser_m)
        self.progress = ((self.k + min(1.0, n / need)) / max(1, len(self.pairs)),
                         f"pair {a}-{b} at {laser_m:.3f} m: {n} of {need} exchanges")
        timed_out = now - t0 > self.ctx.options.timeout_s
        if n < need and not timed_out:
            return
        rec = dc.pair_recording(snapshot, a, b, laser_m, since)
        self.recording = None
        if rec.n < MIN_PAIR_EXCHANGES:
            self.fail(f"pair {a}-{b}: only {rec.n} exchanges in {self.ctx.options.timeout_s:g} s; "
                      "are both devices powered and ranging?")
            return
        self._pair_done(rec)

    def _pair_done(self, rec) -> None:
        ok, msg = dc.regime_message(rec, self.ctx.radio.prf_mhz) if self.ctx.radio else (True, "")
        if not ok:
            self.say(msg, "warning")
        self.say(f"{rec.a}-{rec.b}: laser {rec.true_m:.3f} m, {rec.n} exchanges, median "
                 f"{_median(rec.measured_m):.3f} m at {_median(rec.rssi_dbm):.1f} dBm")
        self.recorded.append(rec)
        if self.ctx.progress is not None:
            self.ctx.progress.put_pair(rec)
        self.k += 1
        mount = HandsRequest("mount", (rec.b,), f"mount {rec.b} back in its place", wait=False)
        self._next()
        self.chores.append(mount)

    def take_chores(self) -> list[HandsRequest]:
        out, self.chores = self.chores, []
        return out

    def cancel(self, now: float) -> None:
        self.recording = None
        self.ctx.station.set_ranging(None)
        super().cancel(now)

    def resume_after_cancel(self) -> None:
        """Ask for the current pair again (after :meth:`cancel`)."""
        if not self.done and not self.fitting:
            self._next()

    # --- the fit -------------------------------------------------------------------------------
    def task_done(self, now: float, value) -> None:
        super().task_done(now, value)
        self._fitted(value)

    def task_failed(self, now: float, message: str) -> None:
        self.fitting = False
        super().task_failed(now, f"the fit failed: {message}")

    def _fitted(self, result) -> None:
        ctx, s = self.ctx, self.ctx.session
        self.fitting = False
        ctx.delays = result
        ctx.pairs = list(self.recorded)
        s.calibrations = dc.calibrations(s.devices, result, self.known, {}, "")
        if result is not None and self.saved_before:
            self.say("device calibration as stored before (not stored again)")
        elif result is not None:
            for w in result.warnings:
                self.say(w, "warning")
            for p in result.flagged:
                self.say(f"pair {p.a}-{p.b} left out (laser {p.true_m:.3f} m, the others say "
                         f"{p.expected_true_m:.3f} m)", "warning")
            ctx.defer(dc.save, ctx.store, s.devices, s.calibrations, {}, clock_kind="",
                      clock_reference="", site=s.site or None, session=ctx.store_session)
            n = 2 * sum(1 for d in s.devices if d.usb and d.eui64 and s.calibrations.get(d.id)
                        and s.calibrations[d.id].source == "measured")
            for c in s.calibrations.values():
                self.say(f"{c.id:<6} hw delay {c.delay_ns:+.3f} +- {c.std_ns:.3f} ns ({c.source})")
            self.say(f"device calibration stored in the database ({n} records)")
        verdict = self.verdict()
        if not verdict.ok and not self.pairs and not self.known:
            self.fail("; ".join(verdict.blockers))
            return
        self.progress = (1.0, "hardware delays in force")
        self.finish(result)


def _median(v) -> float:
    v = np.asarray(v, dtype=float)
    v = v[np.isfinite(v)]
    return float(np.median(v)) if v.size else math.nan
