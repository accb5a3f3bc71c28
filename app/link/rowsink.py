"""Exchange rows on their way out: one row per exchange (the best report), and the CSV.

``Deduper`` keeps the best report of each exchange (the responder's six timestamps, else the
initiator's own report, else one a gateway relayed) with bounded memory; ``CsvSpool`` writes
rows as they are decided (docs/protocol.md, "Recording").
"""

from __future__ import annotations

import math
from collections import deque
from typing import Callable, Iterable

from app.core.ranging.exchange import EXCHANGE_FIELD_NAMES, TIMESTAMP_FIELDS

#: Columns of the exchanges CSV written by ``uwbc record``.
CSV_COLUMNS: tuple[str, ...] = EXCHANGE_FIELD_NAMES + ("side", "slot", "reported_ppm", "over_air",
                                                       "reply_delay_ticks", "measured_s")


def exchange_key(row: dict) -> tuple:
    """What identifies one exchange across its reports."""
    return (row["initiator"], row["responder"], row["slot"], row["poll_tx"])


def report_rank(row: dict) -> int:
    """Which report of an exchange the CSV keeps: the responder's (six timestamps), else the
    initiator's own, else one relayed over the air by a gateway."""
    if row.get("side") == "responder":
        return 2
    return 0 if row.get("over_air") else 1


class Deduper:
    """One row per exchange with bounded memory, rows passed on to ``sink`` as decided.

    A responder's report is passed on at once. An initiator's report waits up to
    ``window_s`` for the responder's report of the same exchange (which replaces it) and is
    passed on alone after that. Keys decided in the last ``window_s`` are remembered so a
    second report is not passed on again.
    """

    def __init__(self, sink: Callable[[dict], None], window_s: float = 30.0) -> None:
        self.sink = sink
        self.window_s = window_s
        self.pending: dict[tuple, dict] = {}
        self._pending_order: deque = deque()  # (arrival time, key), oldest first
        self.done: set = set()
        self._done_order: deque = deque()
        self.count = 0
        self.duplicates = 0
        #: Labels of the devices on the recorder's ports (None: unknown). A relayed row of
        #: an exchange neither of whose ends is among them has no better report to wait for.
        self.local: frozenset | None = None

    def add(self, row: dict, now: float) -> None:
        key = exchange_key(row)
        local = self.local
        if key in self.done:
            self.duplicates += 1
        elif (row.get("side") == "responder" or (
                local is not None and row.get("over_air") and key not in self.pending
                and row["initiator"] not in local and row["responder"] not in local)):
            self.pending.pop(key, None)
            self._emit(key, row, now)
        elif key in self.pending:
            self.duplicates += 1
            if report_rank(row) > report_rank(self.pending[key]):
                self.pending[key] = row  # the initiator's own report beats a relayed one
        else:
            self.pending[key] = row
            self._pending_order.append((now, key))
        self.expire(now)

    def _emit(self, key: tuple, row: dict, now: float) -> None:
        self.done.add(key)
        self._done_order.append((now, key))
        self.count += 1
        self.sink(row)

    def expire(self, now: float) -> None:
        """Pass on initiator reports that waited long enough; forget old keys."""
        limit = now - self.window_s
        order = self._pending_order
        while order and order[0][0] <= limit:
            _, key = order.popleft()
            row = self.pending.pop(key, None)
            if row is not None:  # not replaced by the responder's report meanwhile
                self._emit(key, row, now)
        order = self._done_order
        while order and order[0][0] <= limit:
            self.done.discard(order.popleft()[1])

    def flush(self) -> None:
        """Pass on everything still waiting (end of the recording)."""
        for key, row in list(self.pending.items()):
            self._emit(key, row, 0.0)
        self.pending.clear()
        self._pending_order.clear()

    @property
    def exchanges(self) -> int:
        return self.count + len(self.pending)


def dedupe_exchanges(rows: Iterable[dict]) -> list[dict]:
    """One row per exchange, the responder's report preferred; first-arrival order."""
    best: dict[tuple, dict] = {}
    for row in rows:
        key = exchange_key(row)
        have = best.get(key)
        if have is None or report_rank(row) > report_rank(have):
            best[key] = row
    return list(best.values())


_DIGITS = {name: (6 if name in ("time_s", "range_m", "reported_ppm", "measured_s") else 2)
           for name in CSV_COLUMNS}
_FORMATS = tuple((name, f"{{:.{_DIGITS[name]}f}}") for name in CSV_COLUMNS)


def csv_cells(row: dict) -> list[str]:
    """The CSV cells of a row in CSV_COLUMNS order (empty where unknown)."""
    out = []
    get = row.get
    for name, fmt in _FORMATS:
        v = get(name)
        if v is None:
            out.append("")
        elif type(v) is float:
            out.append(fmt.format(v) if v == v and v not in (math.inf, -math.inf) else "")
        else:
            out.append(str(v))
    return out


def complete(row: dict) -> bool:
    """True when a row has all six timestamps."""
    return all(row.get(k) is not None for k in TIMESTAMP_FIELDS)


class CsvSpool:
    """Writes exchange rows as they are decided into a temporary ``.OUT.XXXXXX.partial``.

    The file is created by the atomic writer (:class:`app.core.files.outputs.AtomicFile`: O_EXCL
    in the target's folder, never through a symlink) and renamed over ``OUT`` by
    :meth:`finish`. Memory stays flat however long the recording; an interrupted recording
    still gets its CSV (finish() is called on interrupt too), and a crash leaves the partial
    file. ``inputs`` (the database, a ports file) are refused as ``OUT``.
    """

    def __init__(self, path, inputs=()) -> None:
        import csv

        from app.core.files.outputs import AtomicFile

        self._file = AtomicFile(path, inputs=inputs, what="exchanges CSV", suffix=".partial",
                                newline="")
        self.path = self._file.path
        self.tmp = self._file.tmp
        self._writer = csv.writer(self._file.fh, lineterminator="\n")
        self._writer.writerow(CSV_COLUMNS)
        self.rows = 0

    def __call__(self, row: dict) -> None:
        from app.core.files.outputs import csv_row

        self._writer.writerow(csv_row(csv_cells(row)))
        self.rows += 1

    def finish(self) -> None:
        """Flush, fsync and rename into place."""
        self._file.commit()

    def discard(self) -> None:
        """Remove the partial file (nothing was recorded)."""
        self._file.discard()
