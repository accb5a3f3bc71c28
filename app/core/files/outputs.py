"""The one writer of every output file (CSV, JSON, YAML, PNG, exports).

:func:`atomic_open` creates a temporary file with ``mkstemp`` (``O_CREAT | O_EXCL``, so a
planted symlink is never followed and two writers never share a temporary file) in the
target's own folder, ``fsync`` s it and renames it over the target: a full disk, a crash or
an interrupt leaves the old file intact. Before anything is written :func:`check_output`
refuses a target that is a directory, lies in a missing folder, or is the same file as one
of the inputs (the database among them), so no input is ever overwritten.

CSV cells go through :func:`csv_cell`: text starting with ``= + - @``, a tab or a carriage
return is prefixed with a single quote (OWASP's rule against spreadsheet formula injection).
"""

from __future__ import annotations

import contextlib
import io
import os
import stat
import tempfile
from pathlib import Path
from typing import IO, Iterable, Iterator

from app.errors import InputError

_FORMULA_START = ("=", "+", "-", "@", "\t", "\r")


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        pass
    try:
        return a.resolve() == b.resolve()
    except (OSError, RuntimeError):
        return False


def check_output(path: str | os.PathLike[str], inputs: Iterable[object] = (),
                 what: str = "output") -> Path:
    """The output path, checked before anything is read, recorded or written.

    Raises InputError (one line naming the file) when it is a directory, its folder does not
    exist, or it is (the same file as) one of ``inputs`` (paths; None entries are skipped).
    """
    p = Path(path)
    if str(p) in ("", "."):
        raise InputError(f"{what}: empty file name")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise InputError(f"{p}: folder {parent} does not exist")
    if p.is_dir():
        raise InputError(f"{p}: is a directory, expected a file name for the {what}")
    for src in inputs:
        if src is None or str(src) in ("", ":memory:"):
            continue
        if _same_file(p, Path(os.fspath(src))):  # type: ignore[arg-type]
            raise InputError(f"{p}: the {what} is the same file as the input {src}; "
                             "choose another output name")
    return p


def _new_mode(target: Path) -> int:
    try:
        st = target.lstat()
        if stat.S_ISREG(st.st_mode):
            return stat.S_IMODE(st.st_mode)
    except OSError:
        pass
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def _fsync_dir(folder: Path) -> None:
    if os.name != "posix":
        return
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


class AtomicFile:
    """A temporary file that becomes ``path`` on :meth:`commit` (or vanishes on :meth:`discard`).

    For outputs written over a long time (a recording's CSV): the rows sit in the temporary
    file ``.NAME.XXXXXX.partial`` beside the target until the end.
    """

    def __init__(self, path: str | os.PathLike[str], *, binary: bool = False,
                 inputs: Iterable[object] = (), what: str = "output", suffix: str = ".tmp",
                 newline: str | None = None) -> None:
        self.path = check_output(path, inputs, what)
        folder = self.path.parent if str(self.path.parent) else Path(".")
        try:
            fd, tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=suffix, dir=folder)
        except OSError as exc:
            raise InputError(f"{self.path}: cannot write ({exc.strerror})") from None
        self.tmp = Path(tmp)
        self._mode = _new_mode(self.path)
        raw = os.fdopen(fd, "wb")
        self.fh: IO = raw if binary else io.TextIOWrapper(raw, encoding="utf-8", newline=newline)
        self.done = False

    def commit(self) -> None:
        """Flush, fsync and rename the temporary file over the target."""
        if self.done:
            return
        try:
            self.fh.flush()
            os.fsync(self.fh.fileno())
            self.fh.close()
            os.chmod(self.tmp, self._mode)
            os.replace(self.tmp, self.path)  # replaces a symlink itself, never its target
        except OSError as exc:
            self.discard()
            raise InputError(f"{self.path}: cannot write ({exc.strerror}); the old file is kept") \
                from None
        self.done = True
        _fsync_dir(self.tmp.parent)

    def discard(self) -> None:
        """Close and remove the temporary file; the target is left as it was."""
        self.done = True
        with contextlib.suppress(OSError, ValueError):
            self.fh.close()
        with contextlib.suppress(OSError):
            self.tmp.unlink()


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike[str], mode: str = "w", *, inputs: Iterable[object] = (),
                what: str = "output", newline: str | None = None) -> Iterator[IO]:
    """Open ``path`` for writing atomically (``"w"`` text UTF-8 or ``"wb"``); see the module."""
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_open mode must be 'w' or 'wb', not {mode!r}")
    f = AtomicFile(path, binary=mode == "wb", inputs=inputs, what=what, newline=newline)
    try:
        yield f.fh
    except BaseException:
        f.discard()
        raise
    try:
        f.commit()
    except OSError as exc:  # pragma: no cover - commit converts OSError itself
        raise InputError(f"{f.path}: cannot write ({exc.strerror})") from None


def write_text(path: str | os.PathLike[str], text: str, *, inputs: Iterable[object] = (),
               what: str = "output") -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically; returns the path."""
    try:
        with atomic_open(path, "w", inputs=inputs, what=what, newline="") as fh:
            fh.write(text)
    except OSError as exc:
        raise InputError(f"{path}: cannot write ({exc.strerror}); the old file is kept") from None
    return Path(path)


def write_bytes(path: str | os.PathLike[str], data: bytes, *, inputs: Iterable[object] = (),
                what: str = "output") -> Path:
    """Write ``data`` to ``path`` atomically; returns the path."""
    try:
        with atomic_open(path, "wb", inputs=inputs, what=what) as fh:
            fh.write(data)
    except OSError as exc:
        raise InputError(f"{path}: cannot write ({exc.strerror}); the old file is kept") from None
    return Path(path)


def csv_cell(value: object) -> object:
    """A CSV cell safe to open in a spreadsheet: formula-like text gets a leading ``'``.

    Numbers (and text that is a plain number such as ``-1.5``) are left as they are.
    """
    if not isinstance(value, str) or not value.startswith(_FORMULA_START):
        return value
    try:
        float(value)
        return value
    except ValueError:
        return "'" + value


def csv_row(row: Iterable[object]) -> list[object]:
    """:func:`csv_cell` applied to every cell of a row."""
    return [csv_cell(c) for c in row]


_YAML_PLAIN_START = "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz_"
_YAML_PLAIN_CHARS = set(_YAML_PLAIN_START + "0123456789.-")
_YAML_WORDS = {"y", "yes", "n", "no", "true", "false", "on", "off", "null", "~"}


def yaml_key(text: str) -> str:
    """A YAML mapping key that reads back as exactly ``text`` (a string).

    Plain only for a name starting with a letter or ``_`` that YAML 1.1 cannot read as a
    boolean or null; everything else (``010``, control characters, U+2028, quotes) is
    written as a double-quoted scalar with JSON escapes, which YAML reads identically.
    """
    import json

    if (text and text[0] in _YAML_PLAIN_START and set(text) <= _YAML_PLAIN_CHARS
            and text.lower() not in _YAML_WORDS):
        return text
    return json.dumps(text, ensure_ascii=True)


def lps_yaml(ids: Iterable[str], positions_m: Iterable[Iterable[float]], header: str) -> str:
    """The Loco Positioning System mapping ``ID: {x: .., y: .., z: ..}`` [m] as text."""
    lines = [f"# {header}"]
    for d, (x, y, z) in zip(ids, positions_m):
        lines.append(f"{yaml_key(d)}: {{x: {x:.4f}, y: {y:.4f}, z: {z:.4f}}}")
    return "\n".join(lines) + "\n"
