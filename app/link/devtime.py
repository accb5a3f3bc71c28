"""When a device measured an event, on the host's clock, from the device's own heartbeats.

A report can reach the laptop long after it was measured: a gateway buffers its events while
its cable is pulled and delivers them after the replug. What was measured when matters (the
tag stop a range belongs to), so the host does not use its receive time. Every device sends a
Heartbeat once a second with its uptime; every event carries the device's sequence number,
consecutive over all events. The uptime of an event is the last heartbeat's uptime plus its
sequence distance from that heartbeat times the device's current event period (from the last
two heartbeats). The device's uptime maps to the host clock with the smallest
(host receive time - uptime) seen this boot: the heartbeat that waited least. ``rate`` is the
device seconds per host second: 1 for real devices (a few ppm apart, negligible here), the
speed of a simulation run faster than the wall clock.
"""

from __future__ import annotations

import math

from app.link.events import Boot, Heartbeat

#: An event is never placed more than this after the last heartbeat before it [s]
#: (heartbeats come once a second).
MAX_AFTER_HEARTBEAT_S = 1.5


class DeviceClock:
    """Maps one device's events to host time [s, the host clock of the receive times]."""

    __slots__ = ("offset_s", "hb_seq", "hb_up_s", "period_s", "boots", "rate")

    def __init__(self, rate: float = 1.0) -> None:
        self.rate = float(rate)
        self.offset_s = math.inf  # host time - device uptime, smallest seen this boot
        self.hb_seq: int | None = None
        self.hb_up_s = 0.0
        self.period_s: float | None = None  # device seconds per event lately
        self.boots = 0

    def see(self, msg, host_s: float) -> float:
        """Host time at which the device created ``msg`` (receive time while unknown)."""
        if isinstance(msg, Boot):
            self.offset_s, self.hb_seq, self.period_s = math.inf, None, None
            self.boots += 1
            return host_s
        if isinstance(msg, Heartbeat):
            up = msg.uptime_ms / 1000.0 / self.rate
            if self.hb_seq is not None and msg.seq > self.hb_seq and up > self.hb_up_s:
                self.period_s = (up - self.hb_up_s) / (msg.seq - self.hb_seq)
            elif self.hb_seq is not None and up < self.hb_up_s:  # a reboot we did not see
                self.offset_s, self.period_s = math.inf, None
            self.hb_seq, self.hb_up_s = msg.seq, up
            self.offset_s = min(self.offset_s, host_s - up)
            return self.offset_s + up
        if self.hb_seq is None or self.period_s is None or not math.isfinite(self.offset_s):
            return host_s
        n = msg.seq - self.hb_seq
        if n < 0:
            return host_s
        up = self.hb_up_s + min(n * self.period_s, MAX_AFTER_HEARTBEAT_S / self.rate)
        return min(self.offset_s + up, host_s)
