"""When a device measured an event, on the host's clock, from the device's own heartbeats.

A report can reach the laptop long after it was measured: a gateway buffers its events while
its cable is pulled and delivers them after the replug. What was measured when matters (the
tag stop a range belongs to), so the host does not use its receive time. Every device sends a
Heartbeat once a second with its uptime; every event carries the device's sequence number,
consecutive over all events. The uptime of an event is the last heartbeat's uptime plus its
sequence distance from that heartbeat times the device's current event period (from the last
two heartbeats). Uptime maps to the host clock as host = offset + uptime / rate: ``rate`` is
device seconds per host second, given (1 for real devices, whose crystals are a few ppm
apart; a simulation's speed) or else estimated from the heartbeats that came promptly (the
device had little buffered) over at least ``RATE_BASELINE_S``; the offset is the smallest
(host receive time - uptime / rate) of recent prompt heartbeats: the one that waited least.
Until the mapping is known (just after a boot) an event gets its receive time.
"""

from __future__ import annotations

import math
from collections import deque

from app.link.events import Boot, Heartbeat

#: An event is never placed more than this after the last heartbeat before it [device s].
MAX_AFTER_HEARTBEAT_S = 1.5
#: A heartbeat counts as prompt when the device had at most this many events buffered.
PROMPT_BUFFERED = 256
#: Host seconds of prompt heartbeats before the rate is estimated.
RATE_BASELINE_S = 2.0
#: Prompt heartbeats kept for the offset.
KEEP = 32


class DeviceClock:
    """Maps one device's events to host time [s, the host clock of the receive times]."""

    __slots__ = ("given_rate", "rate", "hb_seq", "hb_up_s", "period_s", "boots", "_prompt", "_first",
                 "offset_s")

    def __init__(self, rate: float | None = None) -> None:
        self.given_rate = None if rate is None else float(rate)
        self.boots = 0
        self._reset()

    def _reset(self) -> None:
        self.rate = self.given_rate
        self.hb_seq: int | None = None
        self.hb_up_s = 0.0
        self.period_s: float | None = None  # device seconds per event lately
        self._prompt: deque = deque(maxlen=KEEP)  # (host s, uptime s) of prompt heartbeats
        self._first: tuple[float, float] | None = None
        self.offset_s = math.inf

    def _heartbeat(self, msg: Heartbeat, host_s: float) -> None:
        up = msg.uptime_ms / 1000.0
        if self.hb_seq is not None and up < self.hb_up_s:  # a reboot whose Boot we did not see
            self._reset()
        if self.hb_seq is not None and msg.seq > self.hb_seq and up > self.hb_up_s:
            self.period_s = (up - self.hb_up_s) / (msg.seq - self.hb_seq)
        self.hb_seq, self.hb_up_s = msg.seq, up
        if msg.buffered > PROMPT_BUFFERED:
            return  # it waited in the device: says nothing about the clocks
        self._prompt.append((host_s, up))
        if self._first is None:
            self._first = (host_s, up)
        if self.given_rate is None:
            h0, u0 = self._first
            if host_s - h0 >= RATE_BASELINE_S and up > u0:
                self.rate = (up - u0) / (host_s - h0)
        if self.rate is not None:
            self.offset_s = min(h - u / self.rate for h, u in self._prompt)

    def see(self, msg, host_s: float) -> float:
        """Host time at which the device created ``msg`` (receive time while unknown)."""
        if isinstance(msg, Boot):
            self._reset()
            self.boots += 1
            return host_s
        if isinstance(msg, Heartbeat):
            self._heartbeat(msg, host_s)
            if self.rate is None or not math.isfinite(self.offset_s):
                return host_s
            return min(self.offset_s + self.hb_up_s / self.rate, host_s)
        if self.hb_seq is None or self.period_s is None or self.rate is None or not math.isfinite(self.offset_s):
            return host_s
        n = msg.seq - self.hb_seq
        if n < 0:
            return host_s
        up = self.hb_up_s + min(n * self.period_s, MAX_AFTER_HEARTBEAT_S)
        return min(self.offset_s + up / self.rate, host_s)
