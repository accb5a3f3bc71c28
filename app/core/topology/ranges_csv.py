"""The ranges CSV read row by row into numpy arrays: memory follows the rows, not the text.

A long recording's ranges file has millions of rows. Reading it as one string and a list of
cells per row took about 15 times the file size in memory; here each row goes straight into
typed arrays that grow in chunks (:class:`_Columns`), so the peak is about the size of the
final arrays (6 numbers of 8 bytes per row) plus one chunk. The format, its checks and
every message are those of :func:`app.core.topology.data.read_ranges` (file, row, line and
column named; see app/core/files/tables.py for the wording).
"""

from __future__ import annotations

import csv
import fnmatch
import io
from typing import Iterable

import numpy as np

from app.core.files.textfiles import iter_lines
from app.errors import InputError

#: Rows per chunk of the growing arrays.
CHUNK_ROWS = 8192
_REQUIRED = ("from", "to", "range_m")
_OPTIONAL = ("std_m", "rssi_dbm")


class _Columns:
    """Parallel typed columns filled row by row; Python lists only for the current chunk."""

    def __init__(self) -> None:
        self.done: list[tuple[np.ndarray, ...]] = []
        self.cur: tuple[list, ...] = ([], [], [], [], [], [])
        self.n = 0

    def add(self, fi: int, ti: int, r: float, s: float, q: float, line: int) -> None:
        for col, v in zip(self.cur, (fi, ti, r, s, q, line)):
            col.append(v)
        self.n += 1
        if len(self.cur[0]) >= CHUNK_ROWS:
            self._seal()

    def _seal(self) -> None:
        if self.cur[0]:
            fi, ti, r, s, q, ln = self.cur
            self.done.append((np.array(fi, dtype=np.int64), np.array(ti, dtype=np.int64),
                              np.array(r, dtype=np.float64), np.array(s, dtype=np.float64),
                              np.array(q, dtype=np.float64), np.array(ln, dtype=np.int64)))
            self.cur = ([], [], [], [], [], [])

    def arrays(self) -> list[np.ndarray]:
        """The six columns, each one array (the chunks are released as they are joined)."""
        self._seal()
        chunks = [list(c) for c in self.done]
        self.done = []
        out = []
        for k in range(6):
            out.append(np.concatenate([c[k] for c in chunks]))
            for c in chunks:  # each chunk's column is released once it is joined
                c[k] = None
        return out


def _number(cell: str, where, column: str, allow_empty: bool) -> float:
    """The float of a cell (NaN for an empty optional one); ``where()`` names the row."""
    c = cell.strip()
    if not c:
        if allow_empty:
            return float("nan")
        raise InputError(f"{where()}, column '{column}': empty cell, a value is required")
    try:
        return float(c)
    except ValueError:
        raise InputError(f"{where()}, column '{column}': {c!r} is not a number") from None


def parse_ranges_lines(lines: Iterable[str], source: str, tags: str):
    """Ranges CSV lines (ends kept) as a checked RangeData; InputError naming the cell."""
    from app.core.topology.data import RangeData

    reader = csv.reader(lines)
    header: list[str] | None = None
    cols = _Columns()
    ids: dict[str, int] = {}
    try:
        for row in reader:
            if not row or all(not c.strip() for c in row):
                continue  # blank line (before the header too)
            if header is None:
                header = [c.strip() for c in row]
                missing = [c for c in _REQUIRED if c not in header]
                if missing:
                    names = ", ".join(f"'{m}'" for m in missing)
                    raise InputError(f"{source}: missing column{'s' if len(missing) > 1 else ''} "
                                     f"{names} (the header has: {', '.join(header)})")
                width = len(header)
                j = {c: header.index(c) for c in _REQUIRED + _OPTIONAL if c in header}
                jf, jt, jr = j["from"], j["to"], j["range_m"]
                js, jq = j.get("std_m"), j.get("rssi_dbm")
                continue
            line = reader.line_num

            def where(n=cols.n, line=line):
                return f"{source}: row {n + 1} (line {line})"

            if len(row) < width:
                short = [c for c in _REQUIRED + _OPTIONAL if c in j and j[c] >= len(row)]
                if short:
                    raise InputError(f"{where()}, column '{short[0]}': row has {len(row)} "
                                     f"cells, header has {width}")
            f, t = row[jf].strip(), row[jt].strip()
            if not (f and t):
                name = "to" if f else "from"
                raise InputError(f"{where()}, column '{name}': empty cell, a value is required")
            r = _number(row[jr], where, "range_m", False)
            s = _number(row[js], where, "std_m", True) if js is not None and js < len(row) \
                else float("nan")
            q = _number(row[jq], where, "rssi_dbm", True) if jq is not None and jq < len(row) \
                else float("nan")
            fi = ids.setdefault(f, len(ids))
            ti = ids.setdefault(t, len(ids))
            cols.add(fi, ti, r, s, q, line)
    except csv.Error as exc:
        raise InputError(f"{source}: line {reader.line_num}: not valid CSV ({exc})") from None
    if header is None:
        raise InputError(f"{source}: empty file, expected a header row")
    if cols.n == 0:
        raise InputError(f"{source}: 0 ranges, at least 1 needed")
    fi, ti, r, s, q, ln = cols.arrays()
    data = RangeData(device_ids=tuple(ids),
                     is_tag=np.array([fnmatch.fnmatchcase(d, tags) for d in ids], dtype=bool),
                     from_index=fi, to_index=ti, range_m=r, std_m=s, rssi_dbm=q,
                     source=source, lines=ln)
    data._check()
    return data


def stream_ranges(path: str, tags: str):
    """Read a ranges CSV file row by row (see the module docstring)."""
    return parse_ranges_lines(iter_lines(path, "CSV file"), str(path), tags)


def parse_ranges_text(text: str, source: str, tags: str):
    """The same reader over text already in memory (lines split at ``\\n`` only)."""
    return parse_ranges_lines(io.StringIO(text), source, tags)
