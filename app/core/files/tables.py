"""CSV input and output with error messages a technician can act on.

Every file the tool reads (exchanges, pairs, samples, ranges, surveys) goes through
:func:`read_csv`, so a bad cell is always reported the same way: file, data row (and the
line in the file), column, and what was wrong. Extra columns are kept so commands can pass
them through.
"""

from __future__ import annotations

import csv
import io
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from app.core.files.outputs import atomic_open, csv_row
from app.core.files.textfiles import read_text
from app.errors import InputError

_KINDS = ("int", "float", "str")


@dataclass(frozen=True)
class Column:
    """Expected column of a CSV file.

    Parameters
    ----------
    name : header name (matched after stripping spaces; case-sensitive).
    kind : ``"int"`` (int64, accepts ``12.0``), ``"float"`` or ``"str"``.
    required : the header must contain it.
    allow_empty : an empty cell is "not measured" (NaN for float, masked for int).
    """

    name: str
    kind: str = "float"
    required: bool = True
    allow_empty: bool = False

    def __post_init__(self) -> None:
        if self.kind not in _KINDS:
            raise ValueError(f"column kind must be one of {_KINDS}, not {self.kind!r}")


@dataclass
class Table:
    """A parsed CSV file.

    ``values[name]`` is an array of the column (int64, float64 or object for strings);
    ``missing[name]`` a boolean array, True where the cell was empty (only for allow_empty
    columns). ``lines[i]`` is the 1-based line in the file of data row i (header is line 1).
    """

    path: str
    header: list[str]
    raw: list[list[str]]
    values: dict[str, np.ndarray] = field(default_factory=dict)
    missing: dict[str, np.ndarray] = field(default_factory=dict)
    lines: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    def __len__(self) -> int:
        return len(self.raw)

    def __contains__(self, name: str) -> bool:
        return name in self.values

    def __getitem__(self, name: str) -> np.ndarray:
        return self.values[name]

    def has_column(self, name: str) -> bool:
        """True when the header has ``name`` (parsed or not)."""
        return name in self.header

    def raw_column(self, name: str) -> list[str]:
        """The cells of any header column as strings (for pass-through)."""
        j = self.header.index(name)
        return [r[j] if j < len(r) else "" for r in self.raw]

    def where(self, i: int, column: str | None = None) -> str:
        """Location text for data row ``i`` (0-based), as used in error messages."""
        text = f"{self.path}: row {i + 1} (line {int(self.lines[i])})"
        return f"{text}, column '{column}'" if column else text


def _to_float(cells: list[str]) -> np.ndarray:
    return np.asarray(cells, dtype=object).astype(np.float64)


def _parse_column(table: Table, col: Column, cells: list[str]) -> None:
    stripped = [c.strip() for c in cells]
    empty = np.fromiter((c == "" for c in stripped), dtype=bool, count=len(stripped))
    if empty.any() and not col.allow_empty:
        i = int(np.argmax(empty))
        raise InputError(f"{table.where(i, col.name)}: empty cell, a value is required")
    if col.kind == "str":
        table.values[col.name] = np.asarray(stripped, dtype=object)
        if col.allow_empty:
            table.missing[col.name] = empty
        return
    filled = ["0" if e else c for c, e in zip(stripped, empty)]
    try:
        if col.kind == "int":
            try:
                arr = np.asarray(filled, dtype=object).astype(np.int64)
            except (ValueError, OverflowError):
                f = _to_float(filled)
                if not np.all(np.isfinite(f)) or np.any(f != np.round(f)) or np.any(np.abs(f) >= 2.0**62):
                    raise ValueError("not integral")
                arr = f.astype(np.int64)
        else:
            arr = _to_float(filled)
            if col.allow_empty:
                arr[empty] = np.nan
    except (ValueError, OverflowError, TypeError):
        _raise_bad_cell(table, col, filled)
        raise  # pragma: no cover - _raise_bad_cell always raises
    table.values[col.name] = arr
    if col.allow_empty:
        table.missing[col.name] = empty


def _raise_bad_cell(table: Table, col: Column, cells: list[str]) -> None:
    for i, c in enumerate(cells):
        try:
            v = float(c)
        except ValueError:
            kind = "an integer" if col.kind == "int" else "a number"
            raise InputError(f"{table.where(i, col.name)}: {c!r} is not {kind}") from None
        if col.kind == "int" and (not math.isfinite(v) or v != round(v)):
            raise InputError(f"{table.where(i, col.name)}: {c!r} is not an integer") from None
    raise InputError(f"{table.path}: column '{col.name}' has values out of range")


def read_csv(
    path: str | os.PathLike[str],
    columns: Sequence[Column],
    *,
    min_rows: int = 1,
    what: str = "rows",
) -> Table:
    """Read a comma-separated file with one header row and check its columns.

    Raises :class:`InputError` naming file, row, line and column for a missing file or
    column, a short row, an empty required cell or text in a number field.
    """
    p = Path(path)
    text = read_text(p, "CSV file")
    return parse_csv(text, columns, source=str(p), min_rows=min_rows, what=what)


def parse_csv(
    text: str,
    columns: Sequence[Column],
    *,
    source: str = "<input>",
    min_rows: int = 1,
    what: str = "rows",
) -> Table:
    """Parse CSV text; see :func:`read_csv`."""
    reader = csv.reader(io.StringIO(text))
    header: list[str] | None = None
    raw: list[list[str]] = []
    lines: list[int] = []
    try:
        for row in reader:
            if header is None:
                if not row or all(not c.strip() for c in row):
                    continue
                header = [c.strip() for c in row]
                continue
            if not row or all(not c.strip() for c in row):
                continue  # blank line
            raw.append(row)
            lines.append(reader.line_num)
    except csv.Error as exc:
        raise InputError(f"{source}: line {reader.line_num}: not valid CSV ({exc})") from None
    if header is None:
        raise InputError(f"{source}: empty file, expected a header row")
    table = Table(path=source, header=header, raw=raw, lines=np.asarray(lines, dtype=np.int64))
    missing_cols = [c.name for c in columns if c.required and c.name not in header]
    if missing_cols:
        names = ", ".join(f"'{m}'" for m in missing_cols)
        raise InputError(
            f"{source}: missing column{'s' if len(missing_cols) > 1 else ''} {names} "
            f"(the header has: {', '.join(header)})"
        )
    if len(raw) < min_rows:
        raise InputError(f"{source}: {len(raw)} {what}, at least {min_rows} needed")
    width = len(header)
    for i, r in enumerate(raw):
        if len(r) < width:
            needed = [c.name for c in columns if c.name in header and header.index(c.name) >= len(r)]
            if needed:
                raise InputError(
                    f"{table.where(i, needed[0])}: row has {len(r)} cells, header has {width}"
                )
    for col in columns:
        if col.name not in header:
            continue
        j = header.index(col.name)
        cells = [r[j] if j < len(r) else "" for r in raw]
        _parse_column(table, col, cells)
    return table


def format_float(value: float, digits: int = 6) -> str:
    """Fixed-point text for a float, empty for NaN (CSV "not available")."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return ""
    return f"{value:.{digits}f}"


def write_csv(
    path: str | os.PathLike[str], header: Sequence[str], rows: Iterable[Sequence[object]],
    *, inputs: Iterable[object] = (),
) -> int:
    """Write rows under a header atomically (:mod:`app.core.files.outputs`); returns row count.

    Cells are written with ``str`` unless already strings; use :func:`format_float` for
    controlled precision. Formula-like text cells are neutralised (:func:`csv_cell`); an
    output that is one of ``inputs`` is refused.
    """
    n = 0
    with atomic_open(path, "w", inputs=inputs, what="CSV output", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(csv_row(header))
        for row in rows:
            w.writerow(csv_row(row))
            n += 1
    return n
