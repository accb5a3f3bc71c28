"""Step 3 controller: topology discovery (paper Section III-B), the tag carried to its stops.

Every device ranges (the devices are mounted: a new phase of data). For each stop the
technician carries the tag there; the stop ends by one rule, for the wizard and the CLI:

    after the dwell (plus the collector's settle time) once ``min(anchors, 4)`` anchors have
    ``min_ranges_per_link`` ranges to the tag there, or ``dwell + timeout_s`` after it began
    (then the stop is kept, with a warning, and the flow decides whether it counts).

Each finished stop is stored for a resumed run with the exchanges collected up to its end.
After the last stop the clock offsets of every device are taken from the exchanges' own
ratios (eq. 5, a :class:`Task`), kept in the session (a device without an estimate keeps
the offset it had) and stored; with ``write_devices`` each measured calibration is written
into the device's memory.
"""

from __future__ import annotations

from dataclasses import replace

from app.core.site.flow import MIN_ANCHORS_PER_STOP, MIN_TAG_STOPS, PageId
from app.errors import CalibrationError, LinkError
from app.workflow import devicecal as dc
from app.workflow import ranges as rg
from app.workflow.steps.base import HandsRequest, Step, Task
from app.workflow.steps.counts import LinkCounter
from app.workflow.steps.resume import exchanges_slice


def apply_clocks(session, clocks: dict, reference: str, kind: str) -> None:
    """Clock offsets into the session's calibrations (a device without one keeps its own)."""
    session.calibrations = {
        k: replace(c, clock_ppm=clocks[k].clock_ppm if k in clocks else
                   (0.0 if k == reference else c.clock_ppm), clock_kind=kind)
        for k, c in session.calibrations.items()}


class TopologyStep(Step):
    """Tag stops, their ranges per anchor, the clock offsets at the end.

    stops : indices of the site's tag stops to visit in order; None: as many as the
    technician likes (:meth:`no_more_stops` ends them; at least MIN_TAG_STOPS).
    """

    page_id = PageId.TOPOLOGY

    def __init__(self, ctx, stops: list[int] | None = None) -> None:
        super().__init__(ctx)
        self.stops = None if stops is None else list(stops)
        self.recorded: list[str] = []      # stop names in recording order
        self.recorded_index: list[int] = []
        self.current: tuple | None = None  # (name, index, t0)
        self.collector = None
        self.saved_rows = 0
        self.tag: str | None = None
        self.open_ended_done = False
        #: Number of stops after which a topology solve is worth showing (the wizard's view).
        self.solve_wanted = 0
        self.clocks_done = False
        #: Ranges per pair and per stop, counted as they arrive (O(new rows) per poll).
        self.counts = LinkCounter()

    # --- set-up ------------------------------------------------------------------------------
    def start(self, now: float) -> None:
        if self.started:
            return
        super().start(now)
        ctx = self.ctx
        self.collector = ctx.station.new_phase()
        ctx.station.set_ranging(None)
        self.tag = ctx.tags[0] if ctx.tags else None
        if self.tag is None:
            self.fail("no tag is connected: connect a tag to carry to the stops")
            return
        prog = ctx.progress
        if prog is not None:
            for name, index, chunk in prog.stops():
                self.collector.add_exchanges(chunk)
                self.recorded.append(name)
                self.recorded_index.append(index)
            self.saved_rows = len(self.collector)
            if self.recorded:
                self.say(f"{len(self.recorded)} tag stop(s) recorded before: not recorded again")
        self._next(now)

    @property
    def todo(self) -> list[int]:
        if self.stops is None:
            return [] if self.open_ended_done else [len(self.recorded)]
        return [k for k in self.stops if k not in self.recorded_index]

    @property
    def total(self) -> int | None:
        return None if self.stops is None else len(self.stops)

    def instruction(self) -> str:
        if self.tag is None:
            return "No tag is connected: connect a tag to carry to the stops."
        todo = self.todo
        if not todo:
            return (f"All {len(self.recorded)} stops recorded. The anchors keep ranging to each "
                    "other while the topology is solved.")
        total = self.total or f"as many as you like (at least {MIN_TAG_STOPS})"
        return (f"<b>Stop {len(self.recorded) + 1}</b> of {total}: carry tag <b>{self.tag}</b> "
                "there, put it down, step away, then press Record.")

    def _next(self, now: float) -> None:
        todo = self.todo
        if todo:
            k = todo[0]
            self.request = HandsRequest("tag_to_stop", (self.tag, k),
                                        f"carry tag {self.tag} to stop {k + 1}")
            n = len(self.recorded)
            self.progress = (n / max(1, self.total or n + 1),
                             f"tag {self.tag} to stop {k + 1} ({n + 1} of {self.total or '?'})")
            return
        self._clocks_task()

    def no_more_stops(self, now: float) -> None:
        """The technician ends an open-ended list of stops."""
        if self.stops is None and self.current is None:
            self.open_ended_done = True
            self.request = None
            self._next(now)

    # --- one stop ----------------------------------------------------------------------------
    def hands_done(self, now: float, value=None) -> None:
        req = self.request
        if req is None or req.action != "tag_to_stop" or self.current is not None:
            return
        super().hands_done(now, value)
        k = req.args[1]
        name = rg.stop_id(self.tag, k)
        self.collector.begin_stop(name, now)
        self.current = (name, k, now)

    def poll(self, now: float, snapshot) -> None:
        ctx = self.ctx
        ex = self.collector.snapshot() if self.collector is not None else snapshot
        self.counts.update(ex)
        stops = self.counts.stop_statuses(ctx.anchors)
        ctx.session.stops = stops
        ctx.session.anchor_links = self.counts.anchor_links(ctx.anchors,
                                                            ctx.options.min_ranges_per_link)
        if self.current is None:
            return
        name, k, t0 = self.current
        st = stops.get(name)
        min_ranges = ctx.options.min_ranges_per_link
        have = st.anchors_with(min_ranges) if st else 0
        need = min(len(ctx.anchors), MIN_ANCHORS_PER_STOP)
        dwell = ctx.options.stop_dwell_s + self.collector.settle_s
        elapsed = now - t0
        n = len(self.recorded)
        self.progress = ((n + min(1.0, elapsed / dwell)) / max(1, self.total or n + 1),
                         f"{name}: {have} of {need} anchors with {min_ranges} ranges")
        if (elapsed >= dwell and have >= need) or elapsed > dwell + ctx.options.timeout_s:
            if have < need:
                self.say(f"{name}: only {have} anchors with {min_ranges} ranges after "
                         f"{elapsed:.0f} s; kept, it helps little", "warning")
            self._stop_done(now, name, k)

    def _stop_done(self, now: float, name: str, k: int) -> None:
        self.collector.end_stop(now)
        self.current = None
        self.recorded.append(name)
        self.recorded_index.append(k)
        ex = self.collector.snapshot()
        if self.ctx.progress is not None:
            self.ctx.progress.put_stop(name, k, exchanges_slice(ex, self.saved_rows))
        self.saved_rows = len(ex)
        self.say(f"{name} recorded")
        if len(self.recorded) >= MIN_TAG_STOPS - 1:
            self.solve_wanted = len(self.recorded)
        self._next(now)

    def cancel(self, now: float) -> None:
        if self.current is not None:
            self.collector.end_stop(now)
        self.current = None
        super().cancel(now)

    def resume_after_cancel(self, now: float) -> None:
        if not self.done and self.task is None:
            self._next(now)

    # --- the clocks ----------------------------------------------------------------------------
    def _clocks_task(self) -> None:
        ctx = self.ctx
        ref = ctx.options.reference_clock or (ctx.ranging[0] if ctx.ranging else "")
        kind = "absolute" if ctx.options.reference_clock else "relative"
        self.clock_reference, self.clock_kind = ref, kind
        stored = ctx.progress.clocks() if ctx.progress is not None else None
        if stored is not None and stored[1:] == (ref, kind):
            self.say("clock offsets as measured before (not stored again)")
            self._take_clocks(stored[0], save=False)
            return
        self.progress = (1.0, "clock offsets ...")
        self.task = Task("clock offsets", dc.clock_offsets, (self.collector.snapshot(), ref))

    def task_done(self, now: float, value) -> None:
        super().task_done(now, value)
        self._take_clocks(value)

    def task_failed(self, now: float, message: str) -> None:
        self.task = None
        self.say(f"clock offsets not measured: {message}", "warning")
        self._take_clocks({})

    def _take_clocks(self, clocks: dict, save: bool = True) -> None:
        ctx, s = self.ctx, self.ctx.session
        ref, kind = self.clock_reference, self.clock_kind
        if clocks:
            apply_clocks(s, clocks, ref, kind)
        if clocks and save:
            ctx.defer(dc.save, ctx.store, s.devices, {}, clocks, clock_kind=kind,
                      clock_reference=ref, site=s.site or None, session=ctx.store_session)
            if ctx.progress is not None:
                ctx.progress.put_clocks(clocks, ref, kind)
            what = "absolute (reference clock on" if kind == "absolute" else "relative to"
            self.say(f"clock offsets {what} {ref}{')' if kind == 'absolute' else ''}: " + ", ".join(
                f"{d} {c.clock_ppm:+.3f}" for d, c in clocks.items()) + " ppm")
        self.clocks = clocks
        self.clocks_done = True
        if ctx.options.write_devices and save:
            self._write_devices()
        ex = self.collector.snapshot()
        self.counts.update(ex)
        s.stops = self.counts.stop_statuses(ctx.anchors)
        s.anchor_links = self.counts.anchor_links(ctx.anchors, ctx.options.min_ranges_per_link)
        ctx.exchanges = ex
        self.finish(ex)

    def _write_devices(self) -> None:
        ctx, s = self.ctx, self.ctx.session
        cfg = ctx.radio
        failed = []
        for c in s.calibrations.values():
            if c.source != "measured":
                continue
            try:
                ctx.station.write_calibration(
                    c.id, dc.device_record(c, cfg.channel, cfg.prf_mhz, ctx.bias_shape()))
            except (LinkError, CalibrationError) as exc:
                failed.append(f"{c.id} ({exc})")
        if failed:
            self.say("writing the calibration into the device's memory failed for "
                     + ", ".join(failed) + "; the database has it", "warning")
        else:
            self.say("calibrations written into the devices' memory")
