"""Exceptions the CLI and GUI boundaries turn into one clear message.

Each carries the process exit code promised in INTERFACES: 1 quality check failed, 2 bad
input, 3 device or link failure. Library code raises these; only the boundaries catch them.
"""


_LINE_BREAKS = {"\r\n": "\\n", "\n": "\\n", "\r": "\\r", "\u2028": "\\u2028",
                "\u2029": "\\u2029", "\x85": "\\x85", "\x0b": "\\x0b", "\x0c": "\\x0c",
                "\x1c": "\\x1c", "\x1d": "\\x1d", "\x1e": "\\x1e"}
#: Longest message [characters]; a value quoted from a file can be huge.
MAX_MESSAGE_CHARS = 2000


def one_line(text: str) -> str:
    """``text`` as exactly one line: line breaks (in a value quoted from a file) escaped."""
    text = str(text).strip()
    for brk, esc in _LINE_BREAKS.items():
        if brk in text:
            text = text.replace(brk, esc)
    if len(text) > MAX_MESSAGE_CHARS:
        text = text[:MAX_MESSAGE_CHARS - 3] + "..."
    return text


class UwbcError(Exception):
    """Base of every error meant for the technician; ``str(e)`` is the whole message.

    The message is always one line (see :func:`one_line`), whatever text it quotes.
    """

    exit_code = 1

    def __str__(self) -> str:
        return one_line(super().__str__())


class InputError(UwbcError, ValueError):
    """Bad input: a file, column, value or option. The message names file, row and column."""

    exit_code = 2


class CalibrationError(InputError):
    """The measurements cannot determine what was asked (e.g. an under-determined delay)."""


class QualityError(UwbcError):
    """The work ran, but its result fails a quality check the user asked for."""

    exit_code = 1


class LinkError(UwbcError):
    """A device or serial link failure: port missing, device silent, unplugged."""

    exit_code = 3


class ProtocolError(LinkError):
    """Bytes on the line that do not form a valid frame or message."""


class StoreError(UwbcError):
    """The calibration database cannot be used (corrupt, newer version, locked)."""

    exit_code = 2
