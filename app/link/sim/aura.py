"""The AURA network of paper Section IV over the physical model.

Talkers (anchors and tags) take turns as initiator. Each talker tries to start a time slot
once per period; when the channel is busy it backs off to the end of the busy slot plus a
small random interval (detect and avoid). A slot is: Hello-and-Poll naming up to
MAX_RESPONDERS responders in order, their Responses (reply delay and clock factor) at fixed
offsets, then the Final (poll_tx, final_tx, every responder's resp_rx and SS-TWR ToF).
Every device that is not transmitting listens; listeners report everything they overhear.
"""

from __future__ import annotations

import heapq
import math
import random
from dataclasses import dataclass

from app.core.ranging.constants import DEFAULT_ANTENNA_DELAY_TICKS, TICK_S, WRAP_40
from app.core.site.layout import Site
from app.link import protocol as P
from app.link.sim.firmware import SimFirmware
from app.link.sim.physics import C_M_S, Clock, LinkBudget, RadioModel

#: Slot timetable [s]: Responses at (k + 1) RESP_SPACING_S, the Final after the last one.
RESP_SPACING_S = 0.5e-3
MAX_RESPONDERS = 6
FINAL_AT_S = (MAX_RESPONDERS + 1) * RESP_SPACING_S
SLOT_S = 5e-3
#: A talker's period is (talkers it hears + 1) slots times this margin.
PERIOD_MARGIN = 1.2
#: Detect and avoid: extra random back-off after a busy slot [s].
BACKOFF_MAX_S = 1e-3
#: A neighbour not heard for this long is not polled any more [s].
NEIGHBOUR_TIMEOUT_S = 3.0
HEARTBEAT_S = 1.0
REBOOT_OFF_S = 0.3
#: Tag walk: dwell at each stop, walk between stops.
TAG_DWELL_S = 5.0
TAG_SPEED_M_S = 1.0
#: Delayed transmissions start on a 512-tick grid (DW1000 DX_TIME ignores the low 9 bits).
_TX_GRID = 512
_SYM_FACTOR = 1.0 / math.sqrt(6.0 / 16.0)


@dataclass
class NetworkStats:
    slots: int = 0
    deferrals: int = 0
    exchanges: int = 0
    packets_lost: int = 0


class Network:
    """All simulated devices of a site and the AURA schedule that drives them."""

    def __init__(self, site: Site, t0: float = 0.0) -> None:
        self.site = site
        self.rng = random.Random(site.seed ^ 0x5EED)
        self.radio = RadioModel(site.uwb, site.range_noise_m)
        self.devices = [SimFirmware(d, site.uwb) for d in site.devices]
        self.by_id = {fw.spec.id: fw for fw in self.devices}
        self._addr_index = {fw.spec.short_addr: k for k, fw in enumerate(self.devices)}
        n = len(self.devices)
        self.clocks = []
        for i, fw in enumerate(self.devices):
            fw.index = i
            self.clocks.append(Clock(fw.spec.clock_ppm, self.rng.uniform(0, WRAP_40), self.rng.uniform(0, 2 * math.pi)))
        self.positions = [list(d.position_m) for d in site.devices]
        self.home = [tuple(d.position_m) for d in site.devices]
        self.extra = [[site.extra_m(a.id, b.id) for b in site.devices] for a in site.devices]
        self.moving = [d.role == "tag" and len(site.tag_path) > 0 for d in site.devices]
        self.parked: dict[int, tuple] = {}
        self.stats = NetworkStats()
        self.busy_until = t0
        self.now = t0
        self._budget_cache: dict[tuple[int, int], tuple[float, LinkBudget]] = {}
        self._heap: list[tuple[float, int, int]] = []  # (time, kind, device index)
        for i, fw in enumerate(self.devices):
            fw.buffering = False
            fw.boot(t0, 0)
            self._push(t0 + self.rng.uniform(0, HEARTBEAT_S), 0, i)
            self._push(t0 + self.rng.uniform(0, SLOT_S * (n + 1)), 1, i)

    # --- schedule ----------------------------------------------------------------------
    def _push(self, t: float, kind: int, i: int) -> None:
        heapq.heappush(self._heap, (t, kind, i))

    def advance(self, until: float, should_stop=None) -> None:
        """Run every scheduled activity up to true time ``until`` [s].

        ``should_stop`` (a callable) is asked every few hundred activities: a simulator far
        behind real time on a loaded machine still stops promptly when told to.
        """
        heap = self._heap
        n = 0
        while heap and heap[0][0] <= until:
            n += 1
            if should_stop is not None and n % 256 == 0 and should_stop():
                return
            t, kind, i = heapq.heappop(heap)
            self.now = t
            fw = self.devices[i]
            if kind == 0:  # heartbeat, reboot handling
                self._housekeeping(t, fw)
                self._push(t + HEARTBEAT_S, 0, i)
            elif kind == 2:  # power back after a reboot
                if fw.powered:
                    fw.boot(t, 1)
            else:
                self._slot_attempt(t, i)
        self.now = max(self.now, until)

    def _housekeeping(self, t: float, fw: SimFirmware) -> None:
        if fw.online:
            fw.heartbeat(t)

    def reboot_due(self, t: float) -> None:
        """Devices whose acknowledged reboot is due go off-line, and come back later."""
        for fw in self.devices:
            if fw.reboot_at is not None and fw.reboot_at <= t:
                self.power_cycle(fw, t)

    def power_cycle(self, fw: SimFirmware, t: float) -> None:
        """Off-line now, boots REBOOT_OFF_S later."""
        fw.reboot_at = None
        fw.online = False
        self._push(t + REBOOT_OFF_S, 2, fw.index)

    def _period(self, fw: SimFirmware, t: float) -> float:
        heard = sum(1 for last in fw.neighbours.values() if t - last < NEIGHBOUR_TIMEOUT_S)
        return (heard + 1) * SLOT_S * PERIOD_MARGIN / self.clocks[fw.index].rate(t)

    def _slot_attempt(self, t: float, i: int) -> None:
        fw = self.devices[i]
        if not (fw.online and fw.ranging and fw.role != P.Role.LISTENER):
            self._push(t + self._period(fw, t), 1, i)
            return
        if t < self.busy_until:
            self.stats.deferrals += 1
            self._push(self.busy_until + self.rng.uniform(0, BACKOFF_MAX_S), 1, i)
            return
        self.busy_until = t + SLOT_S
        self._run_slot(t, i)
        self._push(t + self._period(fw, t), 1, i)

    # --- geometry and radio -----------------------------------------------------------
    def position(self, i: int, t: float) -> tuple:
        if i in self.parked:
            return self.parked[i]
        if not self.moving[i]:
            return self.positions[i]
        return _tag_position(self.site.tag_path, t)

    def budget(self, i: int, j: int, t: float) -> LinkBudget:
        key = (i, j) if i < j else (j, i)
        hit = self._budget_cache.get(key)
        dynamic = self.moving[i] or self.moving[j]
        if hit is not None and (not dynamic or t - hit[0] < 0.05):
            return hit[1]
        a, b = self.position(i, t), self.position(j, t)
        d = math.sqrt((a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2 + (a[2] - b[2]) ** 2)
        tx_db = 0.5 * (self.devices[i].config.tx_power_db + self.devices[j].config.tx_power_db)
        extra = 0.0 if self.displaced(i) or self.displaced(j) else self.extra[i][j]
        bud = self.radio.budget(d, extra, tx_db)
        self._budget_cache[key] = (t, bud)
        return bud

    def displaced(self, i: int) -> bool:
        """True while a fixed device stands away from where the site puts it (a pair set up
        for calibration, a moved anchor): its named NLOS links do not apply there (the
        obstacles belong to the installed positions); back home, they apply again."""
        if self.moving[i] or i in self.parked:
            return False
        return math.dist(self.positions[i], self.home[i]) > 1e-6

    def invalidate(self) -> None:
        """Geometry changed (a device moved): recompute link budgets."""
        self._budget_cache.clear()

    def _hears(self, tx: SimFirmware, rx: SimFirmware) -> bool:
        c1, c2 = tx.config, rx.config
        return (rx.online and c1.channel == c2.channel and c1.prf_mhz == c2.prf_mhz
                and c1.preamble == c2.preamble and c1.data_rate_kbps == c2.data_rate_kbps)

    def _receive(self, tx: int, rx: int, t_dep: float, sigma_factor: float):
        """One reception: (rx timestamp [ticks, unwrapped float], budget) or None if lost."""
        bud = self.budget(tx, rx, t_dep)
        if self.rng.random() < bud.p_loss:
            self.stats.packets_lost += 1
            return None
        fw = self.devices[rx]
        noise = self.rng.gauss(0.0, bud.sigma_m * sigma_factor) / C_M_S
        t_arr = t_dep + (bud.path_m + bud.bias_m) / C_M_S + 0.5 * fw.spec.hw_delay_ns * 1e-9 + noise
        ts = self.clocks[rx].ticks(t_arr) - (fw.antenna_delay[1] - DEFAULT_ANTENNA_DELAY_TICKS)
        return float(round(ts)), bud

    def _tx_stamp(self, i: int, t_dep: float) -> float:
        """Reported TX timestamp of a transmission leaving the antenna at t_dep."""
        fw = self.devices[i]
        ts = self.clocks[i].ticks(t_dep - 0.5 * fw.spec.hw_delay_ns * 1e-9)
        return float(round(ts)) + (fw.antenna_delay[0] - DEFAULT_ANTENNA_DELAY_TICKS)

    def _delayed_tx(self, i: int, stamp: float, t_guess: float) -> float:
        """True antenna departure of a delayed transmission with reported timestamp ``stamp``."""
        fw = self.devices[i]
        t_chip = self.clocks[i].true_time(stamp - (fw.antenna_delay[0] - DEFAULT_ANTENNA_DELAY_TICKS), t_guess)
        return t_chip + 0.5 * fw.spec.hw_delay_ns * 1e-9

    def _diag(self, bud: LinkBudget, fw: SimFirmware) -> P.RxDiag:
        r, f, c, a1, a2, a3, n, sn = self.radio.diagnostics(bud.rssi_dbm, bud.fp_dbm, self.rng)
        return P.RxDiag(r, f, c, a1, a2, a3, n, sn, fw.spec.temperature_c)

    # --- one slot ---------------------------------------------------------------------
    def _run_slot(self, t: float, i: int) -> None:
        self.stats.slots += 1
        ini = self.devices[i]
        devs = self.devices
        slot = ini.slot_counter
        ini.slot_counter = (slot + 1) & 0xFFFF
        live = sorted(a for a, last in ini.neighbours.items() if t - last < NEIGHBOUR_TIMEOUT_S)
        chosen: list[int] = []
        if live:
            k = min(MAX_RESPONDERS, len(live))
            start = ini.poll_cursor % len(live)
            chosen = [live[(start + m) % len(live)] for m in range(k)]
            ini.poll_cursor = start + k
        addr_index = self._addr_index
        resp_idx = [addr_index[a] for a in chosen if a in addr_index]
        audience = [j for j in range(len(devs)) if j != i and self._hears(ini, devs[j])]
        # Devices in monitor mode with a host to report to: Finals always, Hellos and
        # Responses only when they report everything (listeners by default).
        monitors = [j for j in audience if devs[j].monitor and devs[j].has_port]
        listeners = [j for j in monitors if devs[j].monitor == P.Monitor.ALL]
        # --- Hello and Poll
        poll_tx = self._tx_stamp(i, t)
        poll_rx: dict[int, tuple] = {}
        for k, r in enumerate(resp_idx):
            if r in audience:
                got = self._receive(i, r, t, _exchange_factor(k))
                if got is not None:
                    poll_rx[r] = got
        for j in audience:
            fw = devs[j]
            if j in poll_rx or (j not in resp_idx and self.rng.random() >= self.budget(i, j, t).p_loss):
                fw.labels[ini.short_addr] = ini.label
                if ini.role != P.Role.LISTENER and fw.role != P.Role.LISTENER:
                    fw.neighbours[ini.short_addr] = t
        for j in listeners:
            got = self._receive(i, j, t, _SYM_FACTOR)
            if got is not None:
                ts, bud = got
                fw = devs[j]
                diag = self._diag(bud, fw)
                fw.emit(lambda seq, fw=fw, ts=ts, diag=diag: P.HeardHello(
                    seq, ini.short_addr, ini.label, slot, int(ts) % WRAP_40, tuple(chosen), diag))
        # --- Responses
        resp_rx: dict[int, tuple] = {}
        resp_info: dict[int, tuple] = {}
        for k, r in enumerate(resp_idx):
            if r not in poll_rx:
                continue
            rf = devs[r]
            if not (rf.ranging and rf.role != P.Role.LISTENER):
                continue
            d_ticks = (k + 1) * RESP_SPACING_S / TICK_S
            stamp = math.floor((poll_rx[r][0] + d_ticks) / _TX_GRID) * _TX_GRID
            t_dep = self._delayed_tx(r, stamp, t + (k + 1) * RESP_SPACING_S)
            ppm = rf.peer_ppm.get(ini.short_addr, float("nan"))
            reply_delay = int(stamp - poll_rx[r][0])
            resp_info[r] = (stamp, reply_delay, ppm)
            got = self._receive(r, i, t_dep, _exchange_factor(k))
            if got is not None:
                resp_rx[r] = got
                ini.labels[rf.short_addr] = rf.label
            for j in monitors:
                if j == r:
                    continue
                heard = self._receive(r, j, t_dep, _SYM_FACTOR)
                if heard is not None:
                    ts, bud = heard
                    fw = devs[j]
                    fw.labels[rf.short_addr] = rf.label
                    if fw.monitor != P.Monitor.ALL:
                        continue
                    diag = self._diag(bud, fw)
                    fw.emit(lambda seq, fw=fw, ts=ts, diag=diag, rf=rf, rd=reply_delay, ppm=ppm: P.HeardResponse(
                        seq, rf.short_addr, rf.label, ini.short_addr, slot, int(ts) % WRAP_40, rd, ppm, diag))
        # --- Final
        final_stamp = math.floor((poll_tx + FINAL_AT_S / TICK_S) / _TX_GRID) * _TX_GRID
        t_fin = self._delayed_tx(i, final_stamp, t + FINAL_AT_S)
        entries = []
        for r in resp_idx:
            if r not in resp_rx:
                continue
            stamp, reply_delay, ppm = resp_info[r]
            r_a = resp_rx[r][0] - poll_tx
            f_ab = 1.0 / (1.0 + ppm * 1e-6) if math.isfinite(ppm) else 1.0
            tof = 0.5 * (r_a - reply_delay * f_ab)  # eq. 7 (eq. 1 when the factor is unknown)
            ini.exchanges += 1
            bud = resp_rx[r][1]
            if ini.has_port:  # the registers only matter for a report to a host
                diag = self._diag(bud, ini)
                q, f = diag.rssi_dbm, diag.fp_dbm
            else:
                diag = None
                q, f = self.radio.levels(bud.rssi_dbm, bud.fp_dbm, self.rng)
            entries.append((r, tof, reply_delay, ppm, q, f))
            ts = (int(poll_tx) % WRAP_40, None, None, int(resp_rx[r][0]) % WRAP_40, int(final_stamp) % WRAP_40, None)
            rf = devs[r]
            ini.emit(lambda seq, ts=ts, rf=rf, tof=tof, ppm=ppm, diag=diag: P.Exchange(
                seq, P.Side.INITIATOR, ini.short_addr, rf.short_addr, ini.label, ini.label_of(rf.short_addr),
                slot, ts, tof * TICK_S * C_M_S, ppm, diag))
        for k, r in enumerate(resp_idx):
            if r not in resp_rx:
                continue
            got = self._receive(i, r, t_fin, _exchange_factor(k))
            if got is None:
                continue
            rf = devs[r]
            f_rx, bud = got
            p_rx, stamp = poll_rx[r][0], resp_info[r][0]
            ra, da = resp_rx[r][0] - poll_tx, final_stamp - resp_rx[r][0]
            rb, db = f_rx - stamp, stamp - p_rx
            tof = (ra * rb - da * db) / (ra + da + rb + db)  # eq. 2
            ppm_now = 1e6 * ((rb + db) / (ra + da) - 1.0)
            rf.peer_ppm[ini.short_addr] = ppm_now
            rf.exchanges += 1
            self.stats.exchanges += 1
            # the registers only matter for a report to a host (the event is built only then)
            diag = self._diag(bud, rf) if rf.has_port else None
            ts = tuple(int(v) % WRAP_40 for v in (poll_tx, p_rx, stamp, resp_rx[r][0], final_stamp, f_rx))
            rf.emit(lambda seq, rf=rf, ts=ts, tof=tof, ppm=ppm_now, diag=diag: P.Exchange(
                seq, P.Side.RESPONDER, ini.short_addr, rf.short_addr, rf.label_of(ini.short_addr), rf.label,
                slot, ts, tof * TICK_S * C_M_S, ppm, diag))
        if monitors:
            # The version-2 Final: per responder its Response RX time, the reply delay and clock
            # factor it sent, the eq. 7 ToF and the initiator's RX level of the Response.
            air = tuple((devs[r].short_addr, int(resp_rx[r][0]) % WRAP_40, rd, tof, ppm, q, f)
                        for r, tof, rd, ppm, q, f in entries)
            ptx, ftx = int(poll_tx) % WRAP_40, int(final_stamp) % WRAP_40
            for j in monitors:
                got = self._receive(i, j, t_fin, _SYM_FACTOR)
                if got is None:
                    continue
                ts, bud = got
                fw = devs[j]
                diag = self._diag(bud, fw)
                fw.emit(lambda seq, fw=fw, ts=ts, diag=diag: P.OverheardFinal(
                    seq, ini.short_addr, fw.label_of(ini.short_addr), slot, int(ts) % WRAP_40, ptx, ftx,
                    tuple(P.OtaEntry(a, fw.label_of(a), rx, rd if rd >= 0 else None, tof, ppm, q, f)
                          for a, rx, rd, tof, ppm, q, f in air), diag))


def _exchange_factor(k: int) -> float:
    """Per-timestamp noise scale so the DS-TWR range of responder k has the declared sigma.

    With RX-timestamp noise e (same sigma on the three receptions), eq. 2 gives
    var(ToF) = sigma^2 (1/4 + (D_A^2 + R_A^2) / S^2), R_A ~ (k+1) s, D_A ~ FINAL_AT - R_A,
    S ~ 2 FINAL_AT.
    """
    ra = (k + 1) * RESP_SPACING_S
    da = FINAL_AT_S - ra
    s = 2.0 * FINAL_AT_S
    return 1.0 / math.sqrt(0.25 + (da * da + ra * ra) / (s * s))


def _tag_position(path, t: float) -> tuple:
    """Position on the tag path at time t: dwell TAG_DWELL_S at each stop, walk between."""
    if len(path) == 1:
        return path[0]
    legs = []
    for a, b in zip(path, path[1:] + path[:1]):
        legs.append((a, b, math.dist(a, b) / TAG_SPEED_M_S))
    cycle = sum(TAG_DWELL_S + w for _, _, w in legs)
    u = t % cycle
    for a, b, w in legs:
        if u < TAG_DWELL_S:
            return a
        u -= TAG_DWELL_S
        if u < w:
            f = u / w
            return tuple(a[m] + f * (b[m] - a[m]) for m in range(3))
        u -= w
    return path[0]
