"""Reading the tool's text input files (CSV, JSON) with one clear message per failure.

Every input goes through here, so the same limits hold for every format: only regular files
(never a device such as ``/dev/zero`` or a FIFO that is read for ever), at most
:data:`MAX_TEXT_BYTES` (:data:`MAX_JSON_BYTES` for JSON), UTF-8 without NUL bytes, and for
JSON strict numbers (no ``NaN``, ``Infinity`` or a literal that overflows to infinity, no
integer beyond 64 bits) and at most :data:`MAX_JSON_DEPTH` levels of nesting. Every message
is one line naming the file (and line and column where the parser knows them).
"""

from __future__ import annotations

import json
import math
import os
import stat
from pathlib import Path
from typing import Any, Iterator

from app.errors import InputError

#: Largest text input [bytes] (a long recording's exchanges CSV stays far below it).
MAX_TEXT_BYTES = 512 * 1024 * 1024
#: Largest JSON input [bytes] (sites, results, exports, coefficients).
MAX_JSON_BYTES = 64 * 1024 * 1024
#: Deepest nesting of arrays and objects any of the tool's JSON formats needs, with margin.
MAX_JSON_DEPTH = 32
_MAX_INT = 2**63


def _open_regular(p: Path, what: str, max_bytes: int) -> int:
    """A read-only descriptor of ``p``, a regular file of at most ``max_bytes`` (by its size
    now; the readers also count what they read); InputError naming it otherwise."""
    try:
        fd = os.open(p, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    except FileNotFoundError:
        raise InputError(f"{p}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"{p}: is a directory, expected a {what}") from None
    except OSError as exc:
        raise InputError(f"{p}: cannot read ({exc.strerror})") from None
    try:
        st = os.fstat(fd)
        if stat.S_ISDIR(st.st_mode):
            raise InputError(f"{p}: is a directory, expected a {what}")
        if not stat.S_ISREG(st.st_mode):
            raise InputError(f"{p}: not a regular file (a device or pipe), expected a {what}")
        if st.st_size > max_bytes:
            raise InputError(f"{p}: {st.st_size} bytes, larger than the {max_bytes} a {what} "
                             "may have")
    except OSError as exc:
        os.close(fd)
        raise InputError(f"{p}: cannot read ({exc.strerror})") from None
    except BaseException:
        os.close(fd)
        raise
    return fd


def read_bytes(path: str | os.PathLike[str], what: str = "file",
               max_bytes: int = MAX_TEXT_BYTES) -> bytes:
    """The bytes of a regular file of at most ``max_bytes``; InputError naming it otherwise."""
    p = Path(path)
    fd = _open_regular(p, what, max_bytes)
    try:
        chunks, total = [], 0
        while True:
            chunk = os.read(fd, 1 << 20)
            if not chunk:
                break
            total += len(chunk)
            if total > max_bytes:
                raise InputError(f"{p}: larger than the {max_bytes} bytes a {what} may have")
            chunks.append(chunk)
        return b"".join(chunks)
    except OSError as exc:
        raise InputError(f"{p}: cannot read ({exc.strerror})") from None
    finally:
        os.close(fd)


def iter_lines(path: str | os.PathLike[str], what: str = "file",
               max_bytes: int = MAX_TEXT_BYTES) -> Iterator[str]:
    """The lines of a regular text file one at a time (ends kept), never all in memory.

    The same promises as :func:`read_text`: a regular file of at most ``max_bytes``, UTF-8
    (a BOM at the start dropped) without NUL bytes; InputError naming the file and line.
    Lines end at a line feed only, as in the text :func:`read_text` returns.
    """
    p = Path(path)
    fd = _open_regular(p, what, max_bytes)
    with os.fdopen(fd, "rb", buffering=1 << 20) as fh:
        total = 0
        try:
            for number, raw in enumerate(fh, start=1):
                total += len(raw)
                if total > max_bytes:
                    raise InputError(f"{p}: larger than the {max_bytes} bytes a {what} may have")
                if number == 1 and raw.startswith(b"\xef\xbb\xbf"):
                    raw = raw[3:]
                try:
                    line = raw.decode("utf-8")
                except UnicodeDecodeError:
                    raise InputError(f"{p}: line {number}: not a text {what} (bytes that are "
                                     "not UTF-8)") from None
                if "\0" in line:
                    raise InputError(f"{p}: line {number}: not a text {what} (a NUL byte)")
                yield line
        except OSError as exc:
            raise InputError(f"{p}: cannot read ({exc.strerror})") from None


def decode_text(data: bytes, source: str, what: str = "text file") -> str:
    """UTF-8 text (a BOM dropped); InputError for other bytes or a NUL byte."""
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data[:exc.start].count(b"\n") + 1
        raise InputError(f"{source}: line {line}: not a text {what} (bytes that are not UTF-8)") \
            from None
    nul = text.find("\0")
    if nul >= 0:
        raise InputError(f"{source}: line {text.count(chr(10), 0, nul) + 1}: not a text {what} "
                         "(a NUL byte)")
    return text


def read_text(path: str | os.PathLike[str], what: str = "text file",
              max_bytes: int = MAX_TEXT_BYTES) -> str:
    """The UTF-8 text of ``path`` (a BOM is dropped); InputError naming the file otherwise."""
    return decode_text(read_bytes(path, what, max_bytes), str(Path(path)), what)


def _line_col(text: str, pos: int) -> tuple[int, int]:
    line = text.count("\n", 0, pos) + 1
    return line, pos - (text.rfind("\n", 0, pos) + 1) + 1


class _BadNumber(ValueError):
    def __init__(self, literal: str) -> None:
        super().__init__(literal)
        self.literal = literal


def _float(s: str) -> float:
    v = float(s)
    if not math.isfinite(v):
        raise _BadNumber(s)
    return v


def _int(s: str) -> int:
    if len(s.lstrip("-")) > 19:
        raise _BadNumber(s)
    v = int(s)
    if abs(v) >= _MAX_INT:
        raise _BadNumber(s)
    return v


def _constant(s: str) -> float:
    raise _BadNumber(s)


def _depth_ok(doc: Any, limit: int) -> bool:
    stack = [(doc, 1)]
    while stack:
        v, d = stack.pop()
        if isinstance(v, (list, dict)):
            if d > limit:
                return False
            stack.extend((x, d + 1) for x in (v.values() if isinstance(v, dict) else v))
    return True


def parse_json(text: str, source: str, max_depth: int = MAX_JSON_DEPTH) -> Any:
    """Strict JSON (see the module docstring); InputError with line and column otherwise."""
    try:
        doc = json.loads(text, parse_float=_float, parse_int=_int, parse_constant=_constant)
    except json.JSONDecodeError as exc:
        raise InputError(f"{source}: line {exc.lineno}, column {exc.colno}: not valid JSON "
                         f"({exc.msg})") from None
    except _BadNumber as exc:
        pos = text.find(exc.literal)
        line, col = _line_col(text, max(pos, 0))
        shown = exc.literal if len(exc.literal) <= 24 else exc.literal[:21] + "..."
        raise InputError(f"{source}: line {line}, column {col}: {shown} is not a finite number "
                         "(NaN, Infinity and numbers beyond 64 bits / 1.8e308 are refused)") from None
    except RecursionError:
        raise InputError(f"{source}: JSON nested deeper than {max_depth} levels") from None
    if not _depth_ok(doc, max_depth):
        raise InputError(f"{source}: JSON nested deeper than {max_depth} levels")
    return doc


def read_json(path: str | os.PathLike[str], what: str = "JSON file",
              max_bytes: int = MAX_JSON_BYTES) -> Any:
    """The parsed JSON document of ``path``; a syntax error names its line and column."""
    text = read_text(path, what, max_bytes)
    return parse_json(text, str(Path(path)))
