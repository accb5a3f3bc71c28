"""Recording: one reader per port, every batch journaled as it arrives, loss counted.

The recorder consumes the readers' shared bounded queue on its own (the caller's) thread.
Each batch of decoded events goes to the journal in one call (one transaction), so a crash
or an unplug loses nothing already received. Loss is counted from each device's event
sequence numbers: a gap between two consecutive numbers of one device is that many lost
events; a Boot event (sequence 0) starts a new count.

Both ends of an exchange report it: the responder with all six timestamps, the initiator
with its three. The journal keeps every report (``reporter``, ``seq``, ``side``). The
exchanges CSV has one row per exchange, identified by (initiator, responder, slot,
poll_tx): the responder's report when it arrived, otherwise the initiator's.
"""

from __future__ import annotations

import logging
import math
import queue
import time
from dataclasses import asdict, dataclass, field
from typing import Callable

from app.errors import LinkError
from app.link import protocol as P
from app.link.device import DeviceClient
from app.link.devtime import DeviceClock
from app.link.otarows import overheard_rows
from app.link.rowsink import (CSV_COLUMNS, CsvSpool, Deduper, complete, csv_cells,  # noqa: F401
                              dedupe_exchanges, exchange_key, report_rank)
from app.link.reader import LinkState, PortReader, Received
from app.link.transport import SerialLink

log = logging.getLogger(__name__)


_KINDS = {P.HeardHello: "hello", P.HeardResponse: "response", P.HeardFinal: "final",
          P.OverheardFinal: "overheard_final",
          P.Heartbeat: "heartbeat", P.Boot: "boot"}


class LossCounter:
    """Sequence gaps of one device's events."""

    __slots__ = ("last", "lost", "received", "duplicates", "boots", "first")

    def __init__(self) -> None:
        self.first: int | None = None  # first sequence number seen since the last Boot
        self.last: int | None = None
        self.lost = 0
        self.received = 0
        self.duplicates = 0
        self.boots = 0

    def see(self, seq: int, boot: bool = False) -> int:
        """Account for one event; returns the events lost just before it."""
        self.received += 1
        gap = 0
        if boot or self.last is None:
            if boot:
                self.boots += 1
            self.first = seq
        elif seq > self.last:
            gap = seq - self.last - 1
        elif seq <= self.last:
            self.duplicates += 1
            return 0
        self.last = seq
        self.lost += gap
        return gap


@dataclass
class PortState:
    """What the recorder knows about one port."""

    port: str
    info: P.Info | None = None
    loss: LossCounter = field(default_factory=LossCounter)
    exchanges: int = 0
    connected: bool = True
    disconnects: int = 0
    overheard: int = 0  # exchange rows relayed over the air (overheard Finals)
    clock: DeviceClock = field(default_factory=DeviceClock)
    #: Events the device still had buffered at its last heartbeat received (its backlog).
    backlog: int | None = None

    @property
    def device_id(self) -> str:
        return self.info.label if self.info is not None else self.port


@dataclass(frozen=True)
class Progress:
    """A progress report (about once a second)."""

    elapsed_s: float
    exchanges: int
    rate_per_s: float
    lost: int
    connected: int
    ports: int


def exchange_row(msg: P.Exchange, time_s: float, reporter: str) -> dict:
    """A journal / CSV row (EXCHANGE_FIELD_NAMES plus side, slot, reported_ppm)."""
    d = msg.diag
    t = msg.timestamps
    return {
        "initiator": msg.initiator, "responder": msg.responder, "time_s": time_s,
        "range_m": msg.range_m, "rssi_dbm": d.rssi_dbm, "fp_dbm": d.fp_dbm,
        "poll_tx": t[0], "poll_rx": t[1], "resp_tx": t[2], "resp_rx": t[3], "final_tx": t[4],
        "final_rx": t[5], "cir_power": d.cir_power, "fp_amp1": d.fp_amp1, "fp_amp2": d.fp_amp2,
        "fp_amp3": d.fp_amp3, "rx_pacc": d.rx_pacc, "std_noise": d.std_noise,
        "temperature_c": d.temperature_c, "reporter": reporter, "seq": msg.seq,
        "side": msg.side.name.lower(), "slot": msg.slot,
        "reported_ppm": msg.clock_ppm if math.isfinite(msg.clock_ppm) else None,
        "over_air": 0, "reply_delay_ticks": None,
    }


def event_row(msg: P.Message, time_s: float, reporter: str) -> dict:
    """A journal event row for a non-exchange device event."""
    payload = {}
    for name in msg.__dataclass_fields__:
        if name == "seq":
            continue
        v = getattr(msg, name)
        if isinstance(v, P.RxDiag):
            v = v._asdict()
        elif isinstance(v, tuple) and v and isinstance(v[0], P.FinalEntry):
            v = [asdict(e) for e in v]
        payload[name] = v
    return {"kind": _KINDS.get(type(msg), type(msg).__name__.lower()), "reporter": reporter,
            "seq": getattr(msg, "seq", None), "time_s": time_s, "payload": payload}


class Recorder:
    """Records from several ports into a journal.

    Parameters
    ----------
    ports : port paths or URLs.
    journal : an object with ``append(rows)`` and ``append_events(rows)`` (the store's
        JournalWriter), or None to keep rows only in memory.
    link_factory : builds each port's Link.
    progress : called with a :class:`Progress` about once a second.
    should_stop : polled; True ends the recording early.
    device_rate : device seconds per host second for the ``measured_s`` of each row
        (app/link/devtime.py): 1 for real devices, a simulation's speed; None: estimated
        from the heartbeats.
    all_gone_s : when every port has been disconnected this long [s], :meth:`run` stops
        early and sets :attr:`all_gone` (None: run on, waiting for reconnects).
    """

    def __init__(self, ports: list[str], journal=None, *, link_factory=SerialLink,
                 queue_size: int = 50_000, progress: Callable[[Progress], None] | None = None,
                 should_stop: Callable[[], bool] | None = None, clock=time.monotonic,
                 batch: int = 2000, sink: Callable[[dict], None] | None = None,
                 window_s: float = 30.0, device_rate: float | None = 1.0,
                 all_gone_s: float | None = None) -> None:
        if not ports:
            raise ValueError("no port to record from")
        self.ports = list(dict.fromkeys(ports))
        self.journal = journal
        self.queue: queue.Queue = queue.Queue(maxsize=queue_size)
        self.readers = [PortReader(p, self.queue, link_factory=link_factory, clock=clock) for p in self.ports]
        self.state = {p: PortState(p, clock=DeviceClock(device_rate)) for p in self.ports}
        self.progress = progress
        self.should_stop = should_stop or (lambda: False)
        self.clock = clock
        self.batch = batch
        self.t0 = clock()
        self.kept: list[dict] = []
        self.dedupe = Deduper(sink if sink is not None else self.kept.append, window_s)
        self.reports = 0
        self.events = 0
        self._last_progress = 0.0
        self._last_count = 0
        self.all_gone_s = all_gone_s
        #: Seconds into the recording when every port was found gone for good, else None.
        self.all_gone: float | None = None
        self._gone_since: float | None = None

    # --- set-up ------------------------------------------------------------------------
    def open(self, identify: bool = True) -> dict[str, P.Info]:
        """Open every port (LinkError naming the first that fails) and ask who is there."""
        opened = []
        try:
            for r in self.readers:
                r.open()
                opened.append(r)
        except LinkError:
            for r in opened:
                r.stop()
            raise
        for r in self.readers:
            r.start()
        self.t0 = self.clock()
        infos = {}
        if identify:
            for r in self.readers:
                try:
                    info = DeviceClient(r).get_info()
                except LinkError:
                    self.close()
                    raise
                self.state[r.name].info = info
                infos[r.name] = info
            self.dedupe.local = frozenset(i.label for i in infos.values())
        return infos

    # --- the recording -----------------------------------------------------------------
    @property
    def lost(self) -> int:
        return sum(s.loss.lost for s in self.state.values())

    @property
    def exchanges(self) -> int:
        """Exchanges received (each counted once, however many devices reported it)."""
        return self.dedupe.exchanges

    def run(self, seconds: float) -> None:
        """Record for ``seconds`` (or until should_stop()); journal every batch."""
        deadline = self.t0 + seconds
        while self.clock() < deadline and not self.should_stop():
            self.poll(min(0.2, max(0.0, deadline - self.clock())))
            self._report()
            if self._every_port_gone():
                break

    def _every_port_gone(self) -> bool:
        """True (and :attr:`all_gone` set) once no port has been connected for all_gone_s."""
        if self.all_gone_s is None:
            return False
        now = self.clock()
        if any(s.connected for s in self.state.values()):
            self._gone_since = None
            return False
        if self._gone_since is None:
            self._gone_since = now
        if now - self._gone_since < self.all_gone_s:
            return False
        self.all_gone = self._gone_since - self.t0
        log.warning("every port (%d) disconnected at %.1f s and none came back in %.0f s: "
                    "stopping", len(self.ports), self.all_gone, self.all_gone_s)
        return True

    def poll(self, timeout: float) -> int:
        """Take one batch off the queue (waiting at most ``timeout``) and journal it."""
        items = []
        try:
            items.append(self.queue.get(timeout=timeout))
        except queue.Empty:
            return 0
        while len(items) < self.batch:
            try:
                items.append(self.queue.get_nowait())
            except queue.Empty:
                break
        self._handle(items)
        return len(items)

    def _handle(self, items: list) -> None:
        ex_rows, ev_rows = [], []
        for it in items:
            if isinstance(it, LinkState):
                st = self.state[it.port]
                st.connected = it.connected
                if not it.connected:
                    st.disconnects += 1
                ev_rows.append({"kind": "link", "reporter": st.device_id, "seq": None,
                                "time_s": it.time_s - self.t0,
                                "payload": {"port": it.port, "connected": it.connected, "reason": it.reason}})
                continue
            if not isinstance(it, Received):
                continue
            st = self.state[it.port]
            msg = it.message
            if not isinstance(getattr(msg, "seq", None), int):
                # A command echoed back (a loopback or echoing port) or a reply out of turn:
                # not a device event; it carries no sequence number to count losses by.
                log.debug("%s: ignored %s, not a device event", it.port, type(msg).__name__)
                continue
            st.loss.see(msg.seq, boot=isinstance(msg, P.Boot))
            t = it.time_s - self.t0
            measured = st.clock.see(msg, it.time_s) - self.t0
            if isinstance(msg, P.Exchange):
                row = exchange_row(msg, t, st.device_id)
                row["measured_s"] = measured
                ex_rows.append(row)
                st.exchanges += 1
                self.dedupe.add(row, it.time_s)
            elif isinstance(msg, P.OverheardFinal):
                rows = overheard_rows(msg, t, st.device_id)
                for row in rows:
                    row["measured_s"] = measured
                ex_rows += rows
                st.exchanges += len(rows)
                st.overheard += len(rows)
                for row in rows:
                    self.dedupe.add(row, it.time_s)
            else:
                if isinstance(msg, P.Heartbeat):
                    st.backlog = msg.buffered
                self.events += 1
                ev_rows.append(event_row(msg, t, st.device_id))
        self.reports += len(ex_rows)
        if self.journal is not None:
            if ex_rows:
                self.journal.append(ex_rows)
            if ev_rows:
                self.journal.append_events(ev_rows)

    def _report(self, force: bool = False) -> None:
        now = self.clock()
        if self.progress is None or (not force and now - self._last_progress < 1.0):
            return
        dt = now - self._last_progress if self._last_progress else now - self.t0
        n = self.exchanges
        rate = (n - self._last_count) / dt if dt > 0 else 0.0
        self._last_progress, self._last_count = now, n
        self.progress(Progress(now - self.t0, n, rate, self.lost,
                               sum(1 for s in self.state.values() if s.connected), len(self.ports)))

    def close(self) -> None:
        """Stop the readers, journal everything they had already received, close the ports."""
        for r in self.readers:
            r.request_stop()
        deadline = self.clock() + 10.0
        while any(r.alive for r in self.readers) or not self.queue.empty():
            if self.poll(0.05) == 0 and self.clock() > deadline:
                break
        for r in self.readers:
            r.stop()
        self.dedupe.flush()

    def summary(self) -> dict:
        """Per-port counts for the session record."""
        out = {}
        for p, st in self.state.items():
            r = next(x for x in self.readers if x.name == p)
            out[p] = {"device": st.device_id, "eui64": st.info.eui64 if st.info else None,
                      "received": st.loss.received, "exchange_reports": st.exchanges,
                      "overheard": st.overheard,
                      "lost": st.loss.lost, "boots": st.loss.boots, "disconnects": st.disconnects,
                      "bad_frames": r.decoder.stats.rejected, "bad_messages": r.stats.bad_messages}
        return out
