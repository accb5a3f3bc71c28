"""Ranges and surveys for system calibration, read from CSV into checked arrays.

Ranges CSV: ``from,to,range_m[,std_m,rssi_dbm]``; repeated rows of a pair are repeated
measurements. Survey CSV: ``id,x,y,z[,std_m]`` with empty cells meaning "not measured".
Every bad value is reported with file, row, line and column (through app.core.files.tables).
"""

from __future__ import annotations

import fnmatch
import math
import re
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from app.core.files.checks import MAX_DISTANCE_M, MAX_RSSI_DBM, MIN_RSSI_DBM
from app.core.files.ids import check_id, is_valid_id
from app.core.files.tables import Column, Table, parse_csv, read_csv
from app.errors import InputError

RANGE_COLUMNS = (
    Column("from", "str"),
    Column("to", "str"),
    Column("range_m", "float"),
    Column("std_m", "float", required=False, allow_empty=True),
    Column("rssi_dbm", "float", required=False, allow_empty=True),
)

SURVEY_COLUMNS = (
    Column("id", "str"),
    Column("x", "float", allow_empty=True),
    Column("y", "float", allow_empty=True),
    Column("z", "float", allow_empty=True),
    Column("std_m", "float", required=False, allow_empty=True),
)

DEFAULT_TAGS_GLOB = "T*"
#: Largest standard deviation a range or survey row may state [m].
MAX_STD_M = 100.0


@dataclass(frozen=True, eq=False)
class RangeData:
    """Range measurements between devices.

    Attributes
    ----------
    device_ids : every device id, in order of first appearance.
    is_tag : (n,) bool, True for tag stops (ids matching the tags glob).
    from_index, to_index : (m,) int, device index of each row's ends.
    range_m : (m,) measured range [m].
    std_m : (m,) per-row standard deviation [m], NaN where not given.
    rssi_dbm : (m,) received level [dBm], NaN where not given.
    source : file name (or description) for messages.
    lines : (m,) 1-based line in the source of each row (0 when built from arrays).
    """

    device_ids: tuple[str, ...]
    is_tag: np.ndarray
    from_index: np.ndarray
    to_index: np.ndarray
    range_m: np.ndarray
    std_m: np.ndarray
    rssi_dbm: np.ndarray
    source: str = "<ranges>"
    lines: np.ndarray | None = None

    @property
    def n_devices(self) -> int:
        return len(self.device_ids)

    @property
    def n_rows(self) -> int:
        return int(self.range_m.size)

    def index(self, device_id: str) -> int:
        """Index of a device id (KeyError if unknown)."""
        return self.device_ids.index(device_id)

    def where(self, i: int) -> str:
        """Location text of row ``i`` for messages."""
        if self.lines is not None and int(self.lines[i]) > 0:
            return f"{self.source}: row {i + 1} (line {int(self.lines[i])})"
        return f"{self.source}: row {i + 1}"

    @classmethod
    def from_rows(
        cls,
        from_ids: Sequence[str],
        to_ids: Sequence[str],
        range_m: Sequence[float],
        std_m: Sequence[float] | None = None,
        rssi_dbm: Sequence[float] | None = None,
        *,
        tags: str = DEFAULT_TAGS_GLOB,
        source: str = "<ranges>",
        lines: Sequence[int] | None = None,
    ) -> "RangeData":
        """Build and check range data from parallel sequences (see :func:`read_ranges`)."""
        f = [str(s).strip() for s in from_ids]
        t = [str(s).strip() for s in to_ids]
        r = np.asarray(range_m, dtype=float).reshape(-1)
        m = r.size
        if len(f) != m or len(t) != m:
            raise InputError(f"{source}: from, to and range_m must have the same length")
        s = np.full(m, np.nan) if std_m is None else np.asarray(std_m, dtype=float).reshape(-1)
        q = np.full(m, np.nan) if rssi_dbm is None else np.asarray(rssi_dbm, dtype=float).reshape(-1)
        ln = None if lines is None else np.asarray(lines, dtype=np.int64)
        ids: dict[str, int] = {}
        fi = np.empty(m, dtype=np.int64)
        ti = np.empty(m, dtype=np.int64)
        for k in range(m):
            fi[k] = ids.setdefault(f[k], len(ids))
            ti[k] = ids.setdefault(t[k], len(ids))
        data = cls(
            device_ids=tuple(ids),
            is_tag=np.array([fnmatch.fnmatchcase(d, tags) for d in ids], dtype=bool),
            from_index=fi, to_index=ti, range_m=r, std_m=s, rssi_dbm=q,
            source=source, lines=ln,
        )
        data._check()
        return data

    def _check(self) -> None:
        if self.n_rows == 0:
            raise InputError(f"{self.source}: no ranges")
        empty = [i for i, d in enumerate(self.device_ids) if d == ""]
        if empty:
            raise InputError(f"{self.source}: a device id is empty")
        for k, d in enumerate(self.device_ids):
            if not is_valid_id(d):
                i = int(np.flatnonzero((self.from_index == k) | (self.to_index == k))[0])
                col = "from" if self.from_index[i] == k else "to"
                check_id(d, f"{self.where(i)}, column '{col}'")
        same = np.flatnonzero(self.from_index == self.to_index)
        if same.size:
            i = int(same[0])
            raise InputError(f"{self.where(i)}, column 'to': a range from "
                             f"{self.device_ids[self.from_index[i]]!r} to itself")
        bad = np.flatnonzero(~np.isfinite(self.range_m))
        if bad.size:
            i = int(bad[0])
            raise InputError(f"{self.where(i)}, column 'range_m': {self.range_m[i]} is not a "
                             "finite range")
        bad = np.flatnonzero((self.range_m <= 0) | (self.range_m > MAX_DISTANCE_M))
        if bad.size:
            i = int(bad[0])
            raise InputError(f"{self.where(i)}, column 'range_m': {self.range_m[i]:g} m is not a "
                             f"possible range (must be positive, at most {MAX_DISTANCE_M:g} m)")
        given = ~np.isnan(self.std_m)
        bad = np.flatnonzero(given & ~(np.isfinite(self.std_m) & (self.std_m > 0)
                                       & (self.std_m <= MAX_STD_M)))
        if bad.size:
            i = int(bad[0])
            raise InputError(f"{self.where(i)}, column 'std_m': {self.std_m[i]:g} is not a "
                             f"positive standard deviation of at most {MAX_STD_M:g} m")
        given = ~np.isnan(self.rssi_dbm)
        bad = np.flatnonzero(given & ~((self.rssi_dbm >= MIN_RSSI_DBM) & (self.rssi_dbm <= MAX_RSSI_DBM)))
        if bad.size:
            i = int(bad[0])
            raise InputError(f"{self.where(i)}, column 'rssi_dbm': {self.rssi_dbm[i]:g} is not an "
                             f"RX level in {MIN_RSSI_DBM:g} ... {MAX_RSSI_DBM:g} dBm")
        if self.is_tag.all():
            raise InputError(f"{self.source}: every device matches the tags pattern; "
                             "there are no anchors (see --tags)")


def _natural_key(device_id: str) -> tuple:
    """Sort key that puts A2 before A10."""
    return tuple((0, int(t), "") if t.isdigit() else (1, 0, t)
                 for t in re.split(r"(\d+)", device_id) if t)


def canonical(data: RangeData) -> RangeData:
    """The same ranges in a canonical order: devices sorted by id (naturally: A2 before A10),
    rows sorted by link and range, every row from the anchor (or the lower id) to the tag.
    The solve's result then does not depend on the order of the rows or on the direction in
    which a link was recorded. Row locations (``lines``) follow their rows."""
    ids = data.device_ids
    order = sorted(range(len(ids)), key=lambda k: _natural_key(ids[k]))
    rank = np.empty(len(ids), dtype=np.int64)
    rank[order] = np.arange(len(ids))
    f, t = rank[data.from_index], rank[data.to_index]
    tag = data.is_tag[order]
    # from the anchor to the tag; between like devices from the lower id
    swap = np.where(tag[f] != tag[t], tag[f], f > t)
    f, t = np.where(swap, t, f), np.where(swap, f, t)
    lo, hi = np.minimum(f, t), np.maximum(f, t)
    rows = np.lexsort((data.range_m, hi, lo))
    return RangeData(device_ids=tuple(ids[k] for k in order), is_tag=tag.copy(),
                     from_index=f[rows], to_index=t[rows], range_m=data.range_m[rows],
                     std_m=data.std_m[rows], rssi_dbm=data.rssi_dbm[rows], source=data.source,
                     lines=None if data.lines is None else data.lines[rows])


def read_ranges(path: str, tags: str = DEFAULT_TAGS_GLOB) -> RangeData:
    """Read a ranges CSV ``from,to,range_m[,std_m,rssi_dbm]``, row by row (bounded memory:
    app/core/topology/ranges_csv.py).

    Raises :class:`InputError` naming file, row, line and column for NaN, infinite,
    negative or zero ranges, self-ranges and bad standard deviations.
    """
    from app.core.topology.ranges_csv import stream_ranges

    return stream_ranges(path, tags)


def parse_ranges(text: str, tags: str = DEFAULT_TAGS_GLOB, source: str = "<ranges>") -> RangeData:
    """Parse ranges CSV text; see :func:`read_ranges`."""
    from app.core.topology.ranges_csv import parse_ranges_text

    return parse_ranges_text(text, source, tags)


@dataclass(frozen=True, eq=False)
class Survey:
    """Surveyed device coordinates (geometric alignment, paper eq. 16).

    Attributes
    ----------
    ids : device id of each row.
    xyz_m : (k, 3) surveyed coordinates [m], NaN where not measured.
    std_m : (k,) per-row standard deviation [m], NaN where not given (then sigma_GA).
    source : file name for messages.
    lines : (k,) line of each row in the file (0 when built from arrays).
    """

    ids: tuple[str, ...]
    xyz_m: np.ndarray
    std_m: np.ndarray
    source: str = "<survey>"
    lines: np.ndarray | None = None

    def where(self, i: int) -> str:
        if self.lines is not None and int(self.lines[i]) > 0:
            return f"{self.source}: row {i + 1} (line {int(self.lines[i])})"
        return f"{self.source}: row {i + 1}"

    @property
    def full_rows(self) -> np.ndarray:
        """(k,) bool: rows with all of x, y and z measured."""
        return np.all(np.isfinite(self.xyz_m), axis=1)

    def coordinates(self, device_ids: Sequence[str], sigma_ga_m: float = math.nan
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """One entry per surveyed coordinate, row by row: (device index in ``device_ids``,
        axis 0..2, value [m], std [m]: the row's std_m, else ``sigma_ga_m``)."""
        order = {d: k for k, d in enumerate(device_ids)}
        idx = np.array([order[d] for d in self.ids], dtype=np.int64)
        rows, axes = np.nonzero(np.isfinite(self.xyz_m))
        std = np.where(np.isnan(self.std_m), sigma_ga_m, self.std_m)
        return idx[rows], axes, self.xyz_m[rows, axes], std[rows]

    @classmethod
    def from_rows(
        cls,
        ids: Sequence[str],
        xyz_m: np.ndarray,
        std_m: Sequence[float] | None = None,
        *,
        source: str = "<survey>",
        lines: Sequence[int] | None = None,
    ) -> "Survey":
        """Build and check a survey; NaN coordinates are "not measured"."""
        xyz = np.asarray(xyz_m, dtype=float).reshape(-1, 3)
        k = xyz.shape[0]
        std = np.full(k, np.nan) if std_m is None else np.asarray(std_m, dtype=float).reshape(-1)
        s = cls(ids=tuple(str(i).strip() for i in ids), xyz_m=xyz, std_m=std, source=source,
                lines=None if lines is None else np.asarray(lines, dtype=np.int64))
        s._check()
        return s

    def _check(self) -> None:
        if len(self.ids) != self.xyz_m.shape[0] or self.std_m.shape[0] != len(self.ids):
            raise InputError(f"{self.source}: ids, coordinates and std_m differ in length")
        seen: dict[str, int] = {}
        for i, d in enumerate(self.ids):
            if d == "":
                raise InputError(f"{self.where(i)}, column 'id': empty device id")
            check_id(d, f"{self.where(i)}, column 'id'")
            if d in seen:
                raise InputError(f"{self.where(i)}, column 'id': {d!r} is surveyed twice "
                                 f"(also {self.where(seen[d])})")
            seen[d] = i
            row = self.xyz_m[i]
            if np.all(np.isnan(row)):
                raise InputError(f"{self.where(i)}: {d!r} has none of x, y, z; leave the row "
                                 "out or fill in what was measured")
            for c, name in enumerate("xyz"):
                if np.isinf(row[c]) or (not np.isnan(row[c]) and abs(row[c]) > 1e5):
                    raise InputError(f"{self.where(i)}, column '{name}': {row[c]:g} is not a "
                                     "possible coordinate")
            s = self.std_m[i]
            if not math.isnan(s) and not (math.isfinite(s) and 0 < s <= MAX_STD_M):
                raise InputError(f"{self.where(i)}, column 'std_m': {s:g} is not a positive "
                                 f"standard deviation of at most {MAX_STD_M:g} m")


def read_survey(path: str) -> Survey:
    """Read a survey CSV ``id,x,y,z[,std_m]``; empty cells are "not measured"."""
    return _survey_from_table(read_csv(path, SURVEY_COLUMNS, what="surveyed devices"))


def parse_survey(text: str, source: str = "<survey>") -> Survey:
    """Parse survey CSV text; see :func:`read_survey`."""
    return _survey_from_table(parse_csv(text, SURVEY_COLUMNS, source=source,
                                        what="surveyed devices"))


def _survey_from_table(table: Table) -> Survey:
    k = len(table)
    xyz = np.column_stack([table["x"], table["y"], table["z"]])
    # tables turns empty cells into NaN; a literal "nan" typed in a cell is not "not measured".
    for c, name in enumerate("xyz"):
        literal = np.isnan(xyz[:, c]) & ~table.missing[name]
        if literal.any():
            i = int(np.flatnonzero(literal)[0])
            raise InputError(f"{table.where(i, name)}: not a number; leave the cell empty "
                             "when it was not measured")
    std = table["std_m"] if "std_m" in table else np.full(k, np.nan)
    if "std_m" in table:
        literal = np.isnan(std) & ~table.missing["std_m"]
        if literal.any():
            i = int(np.flatnonzero(literal)[0])
            raise InputError(f"{table.where(i, 'std_m')}: not a number")
    return Survey.from_rows(table["id"], xyz, std, source=table.path, lines=table.lines)


@dataclass(frozen=True, eq=False)
class Pairs:
    """Rows of a :class:`RangeData` grouped by unordered device pair.

    i, j : (P,) device indices with i < j. row_pair : (m,) pair of each row.
    count : (P,) rows per pair. median_m : (P,) median range [m] (robust, for starting values).
    all_default : (P,) True where no row of the pair has its own std_m (sigma_UWB applies).
    """

    i: np.ndarray
    j: np.ndarray
    row_pair: np.ndarray
    count: np.ndarray
    median_m: np.ndarray
    all_default: np.ndarray

    @property
    def size(self) -> int:
        return int(self.i.size)

    def mean_sigma(self, data: RangeData, sigma_uwb_m: float) -> tuple[np.ndarray, np.ndarray]:
        """Weighted mean range (P,) [m] and its sigma (P,) [m]: each row has sigma std_m when
        given, else ``sigma_uwb_m``; the mean of k rows of equal sigma has sigma / sqrt(k)."""
        s = np.where(np.isnan(data.std_m), sigma_uwb_m, data.std_m)
        w = 1.0 / s**2
        sw = np.bincount(self.row_pair, weights=w, minlength=self.size)
        swr = np.bincount(self.row_pair, weights=w * data.range_m, minlength=self.size)
        return swr / sw, 1.0 / np.sqrt(sw)

    def within_scatter(self, data: RangeData) -> tuple[float, int]:
        """Pooled standard deviation [m] of repeated rows about their pair mean, and its
        degrees of freedom (pairs without own std_m only); (nan, 0) without repeats."""
        use = self.all_default[self.row_pair]
        mean = (np.bincount(self.row_pair, weights=data.range_m, minlength=self.size)
                / self.count)
        dev2 = np.where(use, (data.range_m - mean[self.row_pair]) ** 2, 0.0)
        dof = int(np.sum(np.where(self.all_default, self.count - 1, 0)))
        if dof <= 0:
            return float("nan"), 0
        return float(np.sqrt(dev2.sum() / dof)), dof


def pair_table(data: RangeData) -> Pairs:
    """Group the rows of ``data`` by unordered pair (see :class:`Pairs`)."""
    n = data.n_devices
    lo = np.minimum(data.from_index, data.to_index)
    hi = np.maximum(data.from_index, data.to_index)
    keys, row_pair = np.unique(lo * n + hi, return_inverse=True)
    count = np.bincount(row_pair)
    order = np.lexsort((data.range_m, row_pair))
    starts = np.concatenate([[0], np.cumsum(count)[:-1]])
    r = data.range_m[order]
    median = 0.5 * (r[starts + (count - 1) // 2] + r[starts + count // 2])
    own = np.bincount(row_pair, weights=(~np.isnan(data.std_m)).astype(float),
                      minlength=keys.size)
    return Pairs(i=keys // n, j=keys % n, row_pair=row_pair, count=count, median_m=median,
                 all_default=own == 0)
