"""A simulated device's USB port: a pseudo-terminal in raw mode behind a stable symlink.

The simulator keeps only the master end. The master runs in packet mode, so the simulator
sees when a host opens the port (pyserial flushes the input queue on open, which reaches
the master as TIOCPKT_FLUSHREAD) and, through POLLHUP, when the last host closes it: the
same information a USB CDC device gets from the host's DTR line. The device writes only
once a host has opened the port and flushed its input (pyserial does on open) or has sent a
frame, so nothing it writes is flushed away.

:class:`PtyServer` serves a simpler byte device (the PANS board) on the same kind of raw
pty, without the USB life cycle.

Unplug: stop writing, let the host read what is already in the pty (waiting at most
DRAIN_TIMEOUT_S), then close the master and remove the symlink; frames the host had not
fully read by then are logged as lost in transit. Replug: a new pty behind the same symlink.
"""

from __future__ import annotations

import array
import fcntl
import logging
import os
import secrets
import select
import struct
import termios
import threading
import time
import tty
from collections import deque
from pathlib import Path

from app.link.framing import FrameDecoder
from app.link.sim.firmware import SimFirmware

log = logging.getLogger(__name__)

TIOCPKT_FLUSHREAD = 0x01
DRAIN_TIMEOUT_S = 5.0
#: The kernel moves written bytes to where FIONREAD counts them asynchronously: the drain is
#: first checked this long after the last write [s, wall clock].
DRAIN_SETTLE_S = 0.05
#: Frames taken from the device buffer into the port's write queue at most.
WRITE_QUEUE = 64
#: What a USB 2.0 full-speed CDC link carries [bytes per simulated second]: 19 bulk packets
#: of 64 bytes per 1 ms frame is 1.216 MB/s on an idle bus; about 1 MB/s in practice. The
#: device writes no faster; what it cannot send waits in its buffer.
USB_CDC_BYTES_PER_S = 1_000_000


def open_raw_pty() -> tuple[int, int, str]:
    """A pseudo-terminal in raw mode (no echo, no CR/LF translation: bytes pass unchanged):
    (master fd, non-blocking; slave fd; slave path, which opens like a serial port)."""
    master, slave = os.openpty()
    tty.setraw(slave)
    os.set_blocking(master, False)
    return master, slave, os.ttyname(slave)


class PtyPort:
    """The port of one USB-connected simulated device."""

    PLUGGED, DRAINING, UNPLUGGED = "plugged", "draining", "unplugged"

    def __init__(self, fw: SimFirmware, link_path: Path) -> None:
        self.fw = fw
        self.link_path = Path(link_path)
        self.state = self.UNPLUGGED
        self.master: int | None = None
        self.slave_name = ""
        self.host_open = False
        self.ready = False
        self.decoder = FrameDecoder()
        self.replies: deque = deque()
        self._wq: deque = deque()  # [tag, bytes still to write]
        self._head_partial = False
        self._garbage_inside: list = []
        self.written = 0
        self.sent: deque = deque()  # (cumulative end offset, (boot, seq) or None)
        self.replug_at: float | None = None
        self._drain_fd: int | None = None
        self._drain_deadline = 0.0
        self._garbage = b""
        self._drop_next = 0
        self._corrupt_next = 0
        self.unplugs = 0
        self.cdc_bytes_per_s = USB_CDC_BYTES_PER_S
        self._budget = 0.0
        self._budget_t: float | None = None

    # --- plug / unplug -----------------------------------------------------------------
    def plug(self) -> None:
        """Create the pty and the symlink (a device appearing on the USB bus)."""
        master, slave, self.slave_name = open_raw_pty()
        os.close(slave)  # the host opens it; POLLHUP tells us when nobody has it open
        fcntl.ioctl(master, termios.TIOCPKT, struct.pack("i", 1))
        self.master = master
        # A fresh, unpredictable name for the new link (never one planted beforehand).
        tmp = self.link_path.with_name(f".{self.link_path.name}.{secrets.token_hex(8)}.new")
        os.symlink(self.slave_name, tmp)
        os.replace(tmp, self.link_path)
        self.state = self.PLUGGED
        self.host_open = False
        self.ready = False
        self.written = 0
        self.sent.clear()
        self.decoder.reset()
        self.replug_at = None
        self._budget_t = None
        log.info("%s: plugged at %s -> %s", self.fw.spec.id, self.link_path, self.slave_name)

    def unplug(self, now: float, seconds: float | None = None) -> None:
        """Start an unplug; the port vanishes once the host has read what is in flight."""
        if self.state != self.PLUGGED:
            if seconds is not None and self.state == self.UNPLUGGED:
                self.replug_at = now + seconds
            return
        self.unplugs += 1
        self.state = self.DRAINING
        self._drain_deadline = now + DRAIN_TIMEOUT_S
        self._drain_settle = time.monotonic() + DRAIN_SETTLE_S
        self.replug_at = None if seconds is None else now + seconds
        try:
            self._drain_fd = os.open(self.slave_name, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        except OSError:
            self._drain_fd = None

    def _finish_unplug(self) -> None:
        unread = self._unread()
        if unread:
            cut = self.written - unread
            for end, tag in self.sent:
                if end > cut and tag is not None:
                    self.fw.drops.in_transit.append(tag)
        # Frames not yet written stay in the device; a half-written one is lost on the line.
        q, self._wq = self._wq, deque()
        if q and self._head_partial:
            tag, _ = q.popleft()
            if tag is not None:
                self.fw.drops.in_transit.append(tag)
        self._head_partial = False
        for tag, frame in reversed(q):
            if tag is not None and tag[0] == self.fw.boot_count:
                self.fw.outbox.appendleft((tag[1], frame))
        if self._drain_fd is not None:
            os.close(self._drain_fd)
            self._drain_fd = None
        if self.master is not None:
            os.close(self.master)
            self.master = None
        try:
            self.link_path.unlink()
        except FileNotFoundError:
            pass
        self.state = self.UNPLUGGED
        self.host_open = self.ready = False
        log.info("%s: unplugged", self.fw.spec.id)

    def close(self) -> None:
        """Shut down for good (simulator exit)."""
        if self._drain_fd is not None:
            os.close(self._drain_fd)
            self._drain_fd = None
        if self.master is not None:
            os.close(self.master)
            self.master = None
        try:
            if self.link_path.is_symlink():
                self.link_path.unlink()
        except OSError:
            pass
        self.state = self.UNPLUGGED

    def _unread(self) -> int:
        fd = self._drain_fd
        if fd is None:
            return 0
        buf = array.array("i", [0])
        try:
            fcntl.ioctl(fd, termios.FIONREAD, buf)
        except OSError:
            return 0
        return buf[0]

    # --- fault injection ---------------------------------------------------------------
    def inject_garbage(self, data: bytes, inside_frame: bool = False) -> None:
        """Garbage bytes between frames, or inside the next event frame (which is then lost)."""
        if inside_frame:
            self._corrupt_next += 1
            self._garbage_inside.append(data)
        else:
            self._garbage += data

    def drop_byte(self, count: int = 1) -> None:
        """The next ``count`` event frames each lose one byte on the line."""
        self._drop_next += count

    # --- the loop's work ---------------------------------------------------------------
    def service(self, now: float, network=None) -> list:
        """Poll the pty: host open/close, commands in, events and replies out."""
        if self.state == self.UNPLUGGED:
            if self.replug_at is not None and now >= self.replug_at:
                self.plug()
            return []
        if self.state == self.DRAINING:
            # Checked from the next loop pass on: the kernel has moved written bytes to
            # where FIONREAD counts them long before.
            if time.monotonic() < self._drain_settle:
                return []
            if self._unread() == 0 or now >= self._drain_deadline:
                self._finish_unplug()
            return []
        commands = []
        p = select.poll()
        p.register(self.master, select.POLLIN | select.POLLHUP)
        events = p.poll(0)
        hup = bool(events and events[0][1] & select.POLLHUP)
        if hup:
            if self.host_open:
                log.info("%s: host closed the port", self.fw.spec.id)
                fw = self.fw
                fw.buffering = False
                fw.drops.no_host += len(fw.outbox) + sum(1 for t, _ in self._wq if t is not None)
                fw.outbox.clear()
                fw.new_host_session()
                self._wq.clear()
                self._head_partial = False
            self.host_open = self.ready = False
            return []
        if not self.host_open:
            self.host_open = True
        for _ in range(8):
            try:
                pkt = os.read(self.master, 4096)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            if not pkt:
                break
            if pkt[0] == 0:
                data = pkt[1:]
                if data:
                    self._became_ready()
                    for msg_type, payload in self.decoder.feed(data):
                        commands.append((msg_type, payload))
            elif pkt[0] & TIOCPKT_FLUSHREAD:
                self._became_ready()
        if self.ready:
            self._refill(now)
            self._write_out()
        return commands

    def _refill(self, now: float) -> None:
        """Byte budget of the USB link since the last pass (at most one second's worth)."""
        last = self._budget_t
        self._budget_t = now
        if last is None:
            self._budget = min(self.cdc_bytes_per_s, 65536.0)
            return
        rate = self.cdc_bytes_per_s
        self._budget = min(rate, self._budget + max(0.0, now - last) * rate)

    def _became_ready(self) -> None:
        if not self.ready:
            self.ready = True
            self.fw.buffering = True

    def _fill(self) -> None:
        fw = self.fw
        q = self._wq
        while self.replies:
            q.append([None, self.replies.popleft()])
        if self._garbage:
            q.append([None, self._garbage])
            self._garbage = b""
        while fw.outbox and len(q) < WRITE_QUEUE:
            seq, frame = fw.outbox.popleft()
            tag = (fw.boot_count, seq)
            if self._drop_next:
                self._drop_next -= 1
                cut = 2 + (seq * 7919) % (len(frame) - 4)
                frame = frame[:cut] + frame[cut + 1:]
                fw.drops.corrupted.append(tag)
                tag = None
            elif self._corrupt_next:
                self._corrupt_next -= 1
                mid = len(frame) // 2
                frame = frame[:mid] + self._garbage_inside.pop(0) + frame[mid:]
                fw.drops.corrupted.append(tag)
                tag = None
            q.append([tag, frame])

    def _write_out(self) -> None:
        """Write queued frames; a frame the kernel takes only partly is continued next time."""
        self._fill()
        q = self._wq
        while q and self._budget >= 1:
            chunk = b"".join(item[1] for item in list(q)[:64])[:int(self._budget)]
            try:
                n = os.write(self.master, chunk)
            except (BlockingIOError, InterruptedError):
                n = 0
            except OSError:
                return
            pos = self.written
            self.written += n
            self._budget -= n
            left = n
            while q and left >= len(q[0][1]):
                tag, data = q.popleft()
                left -= len(data)
                pos += len(data)
                self.sent.append((pos, tag))
                self._head_partial = False
            if left:
                q[0][1] = q[0][1][left:]
                self._head_partial = True
            if n < len(chunk):
                break
            self._fill()
        while len(self.sent) > 1024:
            self.sent.popleft()


class PtyServer:
    """Serves a byte device that needs no USB life cycle on a raw pseudo-terminal (the PANS
    board of app.link.pans_sim): ``path`` opens like a serial port.

    The device has ``feed(data, now_s)``, ``take_output(now_s) -> bytes`` and
    ``next_due_s() -> float | None`` (when it next has output without input), on the
    monotonic clock. One thread; use as a context manager (stopped and joined on exit). The
    slave end stays open here, so a host may close and open the port again; closing the
    server is the cable pulled (the host's next read fails).
    """

    def __init__(self, device) -> None:
        self.device = device
        self._master, self._slave, self.path = open_raw_pty()
        self._wake_r, self._wake_w = os.pipe()
        self._running = False
        self._thread = threading.Thread(target=self._loop, name="sim-pty-server", daemon=True)

    def __enter__(self) -> "PtyServer":
        self._running = True
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._running:
            self._running = False
            os.write(self._wake_w, b"x")
            self._thread.join(timeout=10)
        for fd in (self._master, self._slave, self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass

    def _loop(self) -> None:
        pending = bytearray()
        dev = self.device
        while self._running:
            pending += dev.take_output(time.monotonic())
            due = dev.next_due_s()
            wait = 0.2 if due is None else min(0.2, max(0.0, due - time.monotonic()))
            writers = [self._master] if pending else []
            readable, writable, _ = select.select([self._master, self._wake_r], writers, [], wait)
            if self._master in readable:
                try:
                    data = os.read(self._master, 4096)
                except OSError:
                    data = b""
                if data:
                    dev.feed(data, time.monotonic())
            if writable and pending:
                try:
                    del pending[: os.write(self._master, bytes(pending[:4096]))]
                except BlockingIOError:
                    pass
