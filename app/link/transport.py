"""The byte-level link to one device: open, close, send, read with a timeout.

Two implementations of the same small interface: :class:`SerialLink` (pyserial: a serial
port path, or a URL such as ``loop://``, ``socket://host:port``, ``rfc2217://host:port``)
on the laptop side, and :class:`FdLink` over a file descriptor (the simulator's end of a
pseudo-terminal). The device links (SLIP frames, 921600 Bd) and the PANS text shell
(app.link.pans, 115200 Bd, lines) both run over them. Failures raise :class:`app.errors.LinkError` with one clear line.
"""

from __future__ import annotations

import errno
import logging
import os
import select
from abc import ABC, abstractmethod

from app.errors import LinkError

log = logging.getLogger(__name__)

#: Default line rate; USB CDC ports ignore it, a real UART needs it to match the firmware.
DEFAULT_BAUDRATE = 921_600


class Link(ABC):
    """A byte stream to one device."""

    name: str

    @abstractmethod
    def open(self) -> None:
        """Open the link (LinkError when it cannot be opened)."""

    @abstractmethod
    def close(self) -> None:
        """Close the link; safe to call twice."""

    @abstractmethod
    def send(self, data: bytes) -> None:
        """Write all of ``data`` (LinkError when the device is gone)."""

    @abstractmethod
    def read(self, timeout: float) -> bytes:
        """Bytes available within ``timeout`` seconds (b"" when none; LinkError when gone)."""

    @property
    @abstractmethod
    def is_open(self) -> bool:
        """True between a successful open() and close() or a failure."""

    def discard_input(self) -> int:
        """Drop the bytes received and not read yet (a text shell's old output is no answer
        to the next command); how many there were."""
        dropped = 0
        while chunk := self.read(0.0):
            dropped += len(chunk)
        return dropped

    def __enter__(self) -> "Link":
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def is_url(name: str) -> bool:
    """True for pyserial URLs (``loop://``, ``socket://``, ``rfc2217://`` ...)."""
    return "://" in name


class SerialLink(Link):
    """A serial port (or pyserial URL) through pyserial, raw 8N1, no flow control."""

    def __init__(self, name: str, baudrate: int = DEFAULT_BAUDRATE) -> None:
        self.name = name
        self.baudrate = baudrate
        self._port = None

    def open(self) -> None:
        import serial  # pyserial: only the laptop side needs it

        try:
            if is_url(self.name):
                self._port = serial.serial_for_url(self.name, baudrate=self.baudrate, timeout=0,
                                                   write_timeout=2.0)
            else:
                self._port = serial.Serial(self.name, baudrate=self.baudrate, timeout=0,
                                           write_timeout=2.0, exclusive=True)
        except (serial.SerialException, OSError, ValueError) as exc:
            self._port = None
            raise LinkError(f"{self.name}: cannot open the port ({_reason(exc)})") from None

    def close(self) -> None:
        port, self._port = self._port, None
        if port is not None:
            try:
                port.close()
            except Exception:  # noqa: BLE001 - a vanished port may fail to close; it is closed anyway
                log.debug("%s: close failed", self.name, exc_info=True)

    @property
    def is_open(self) -> bool:
        return self._port is not None

    def discard_input(self) -> int:
        """Drop what the driver holds unread (pyserial's ``reset_input_buffer``)."""
        import serial

        if self._port is None:
            raise LinkError(f"{self.name}: port is not open")
        try:
            waiting = self._port.in_waiting
            self._port.reset_input_buffer()
        except (serial.SerialException, OSError) as exc:
            self.close()
            raise LinkError(f"{self.name}: cannot use the port ({_reason(exc)})") from None
        return int(waiting or 0)

    def send(self, data: bytes) -> None:
        import serial

        if self._port is None:
            raise LinkError(f"{self.name}: port is not open")
        try:
            self._port.write(data)
        except (serial.SerialException, OSError) as exc:
            self.close()
            raise LinkError(f"{self.name}: write failed ({_reason(exc)})") from None

    def read(self, timeout: float) -> bytes:
        import serial

        port = self._port
        if port is None:
            raise LinkError(f"{self.name}: port is not open")
        try:
            fd = port.fileno() if hasattr(port, "fd") else None
        except Exception:  # noqa: BLE001 - URL handlers have no descriptor
            fd = None
        try:
            if fd is not None:
                # One select and one read of whatever is there: low latency, no busy loop.
                ready, _, _ = select.select([fd], [], [], timeout)
                if not ready:
                    return b""
                data = os.read(fd, 65536)
                if not data:
                    raise LinkError(f"{self.name}: device disconnected")
                return data
            port.timeout = timeout
            first = port.read(1)
            if not first:
                return b""
            waiting = port.in_waiting
            return first + (port.read(waiting) if waiting else b"")
        except OSError as exc:
            if exc.errno in (errno.EAGAIN, errno.EINTR):
                return b""
            self.close()
            raise LinkError(f"{self.name}: read failed ({_reason(exc)})") from None
        except serial.SerialException as exc:
            self.close()
            raise LinkError(f"{self.name}: read failed ({_reason(exc)})") from None


class FdLink(Link):
    """A link over an open, non-blocking file descriptor (the simulator's pty master)."""

    def __init__(self, fd: int, name: str = "fd") -> None:
        self._fd: int | None = fd
        self.name = name
        os.set_blocking(fd, False)

    def open(self) -> None:
        if self._fd is None:
            raise LinkError(f"{self.name}: closed links cannot be re-opened")

    def close(self) -> None:
        fd, self._fd = self._fd, None
        if fd is not None:
            os.close(fd)

    @property
    def is_open(self) -> bool:
        return self._fd is not None

    @property
    def fd(self) -> int:
        if self._fd is None:
            raise LinkError(f"{self.name}: link is closed")
        return self._fd

    def send(self, data: bytes) -> None:
        """Write what the kernel accepts now; raise LinkError on a dead descriptor."""
        view = memoryview(data)
        while view:
            try:
                n = os.write(self.fd, view)
            except BlockingIOError:
                raise LinkError(f"{self.name}: output buffer full") from None
            except OSError as exc:
                raise LinkError(f"{self.name}: write failed ({_reason(exc)})") from None
            view = view[n:]

    def try_send(self, data: bytes) -> int:
        """Write as much as fits without blocking; returns the number of bytes written."""
        try:
            return os.write(self.fd, data)
        except BlockingIOError:
            return 0
        except OSError as exc:
            raise LinkError(f"{self.name}: write failed ({_reason(exc)})") from None

    def read(self, timeout: float) -> bytes:
        ready, _, _ = select.select([self.fd], [], [], timeout)
        if not ready:
            return b""
        try:
            return os.read(self.fd, 65536)
        except BlockingIOError:
            return b""
        except OSError as exc:
            raise LinkError(f"{self.name}: read failed ({_reason(exc)})") from None


def _reason(exc: BaseException) -> str:
    text = getattr(exc, "strerror", None) or str(exc) or type(exc).__name__
    return text.splitlines()[0] if text else type(exc).__name__
