"""Commands a gateway relays over the air: latency, loss, and the gateway's reply memory.

The host sends ``Relay(token, target, command)`` to the gateway on its USB port. The gateway
transmits the command over the air; after ``latency_s`` the target receives it (unless it is
lost: ``loss`` per direction on top of the link's own packet loss, or the target is off or
``deaf``), executes it through its ordinary command handling (its reply memory makes a
retried inner token harmless) and answers; the answer travels back the same way and the
gateway sends ``RelayReply`` with the host's token, remembering it so a retried token is
answered at once. Nothing comes back on loss: the host retries.
"""

from __future__ import annotations

import heapq
import itertools
import random

from app.link import protocol as P

#: Default one-way latency of a relayed command [simulated s]: the gateway waits for a free
#: moment in the AURA schedule, then the frame and the target's processing.
LATENCY_S = 0.02
#: Default extra loss per direction (besides the link's own packet loss).
LOSS = 0.0
#: Relayed replies a gateway remembers by token.
MEMORY = 64


class RelayAir:
    """Relayed commands in flight over a :class:`app.link.sim.aura.Network`."""

    def __init__(self, network, rng: random.Random) -> None:
        self.network = network
        self.rng = rng
        self.loss = LOSS
        self.latency_s = LATENCY_S
        self.deaf: set[str] = set()
        self._heap: list = []
        self._order = itertools.count()
        self._inflight: set[tuple[int, int]] = set()
        self._memory: dict[int, dict[int, P.RelayReply]] = {}
        self.sent = self.delivered = self.lost = self.answered = 0

    def submit(self, port, gateway, msg: P.Relay, now: float) -> None:
        """A Relay command arrived on the gateway's port."""
        mem = self._memory.setdefault(gateway.index, {})
        if msg.token in mem:
            port.replies.append(mem[msg.token].encode())
            return
        key = (gateway.index, msg.token)
        if key in self._inflight:
            return  # still on its way: the retry is not sent again
        self._inflight.add(key)
        self.sent += 1
        heapq.heappush(self._heap, (now + self.latency_s, next(self._order), "out", port, gateway, msg))

    def _through(self, a, b, now: float) -> bool:
        net = self.network
        if not (a.online and b.online) or b.spec.id in self.deaf or a.spec.id in self.deaf:
            return False
        if not net._hears(a, b):
            return False
        p = net.budget(a.index, b.index, now).p_loss
        return self.rng.random() >= self.loss and self.rng.random() >= p

    def service(self, now: float) -> None:
        """Deliver what is due."""
        heap = self._heap
        while heap and heap[0][0] <= now:
            _, _, leg, port, gw, msg = heapq.heappop(heap)
            if leg == "out":
                target = next((d for d in self.network.devices if d.short_addr == msg.target_addr), None)
                if target is None or not self._through(gw, target, now):
                    self._inflight.discard((gw.index, msg.token))
                    self.lost += 1
                    continue
                self.delivered += 1
                reply = target.handle(msg.command, now)
                if isinstance(msg.command, (P.SetConfig, P.SetAntennaDelay)):
                    self.network.invalidate()
                if reply is None or not self._through(target, gw, now):
                    self._inflight.discard((gw.index, msg.token))
                    self.lost += 1
                    continue
                back = P.RelayReply(msg.token, msg.target_addr, reply)
                heapq.heappush(heap, (now + self.latency_s, next(self._order), "back", port, gw, back))
            else:
                self._inflight.discard((gw.index, msg.token))
                mem = self._memory.setdefault(gw.index, {})
                mem[msg.token] = msg
                if len(mem) > MEMORY:
                    mem.pop(next(iter(mem)))
                if gw.online:
                    self.answered += 1
                    port.replies.append(msg.encode())

    def stats(self) -> dict:
        return {"sent": self.sent, "delivered": self.delivered, "lost": self.lost,
                "answered": self.answered, "loss": self.loss, "latency_s": self.latency_s,
                "deaf": sorted(self.deaf)}
