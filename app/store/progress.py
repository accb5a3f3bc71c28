"""The progress of a commissioning run, kept so a run killed at any moment resumes.

A run (``commission_runs``, migration 4) is found again by its key: the kind (``commission``
for ``uwbc commission``, ``wizard``), the site and the output folder. Its ``state`` is a JSON
document the step controllers write at every step (app.workflow.steps.resume); each finished
piece of recording is one item (``commission_items``): JSON metadata plus numpy arrays. An
item is written in one transaction when it is complete, so after ``kill -9`` a run has every
item it finished and nothing half-written.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from app.errors import StoreError
from app.store.base import guarded
from app.store.journal import to_json
from app.store.values import utc_now


@dataclass(frozen=True)
class RunRecord:
    """One commissioning run as the database keeps it (``step`` is the PageId reached)."""

    id: int
    kind: str
    site: str
    out_dir: str
    step: int
    state: dict
    started_at: str
    updated_at: str
    finished_at: str | None
    resumed: int


@dataclass(frozen=True)
class RunItem:
    """A finished piece of recording: ``meta`` (JSON) and ``arrays`` {name: ndarray}."""

    kind: str
    name: str
    seq: int
    meta: dict
    arrays: dict


def _pack(arrays: Mapping[str, np.ndarray] | None) -> bytes | None:
    if not arrays:
        return None
    buf = io.BytesIO()
    np.savez(buf, **{k: np.asarray(v) for k, v in arrays.items()})
    return buf.getvalue()


def _unpack(blob: bytes | None) -> dict:
    if not blob:
        return {}
    with np.load(io.BytesIO(blob), allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


_RUN_COLS = "id, kind, site, out_dir, step, state, started_at, updated_at, finished_at, resumed"


class ProgressMixin:
    """Commissioning runs and their items (mixed into CalibrationStore)."""

    def _run(self, row) -> RunRecord:
        state = self._load_json(row[5], "commissioning progress") or {}
        return RunRecord(int(row[0]), row[1], row[2], row[3], int(row[4]), dict(state),
                         row[6], row[7], row[8], int(row[9]))

    @guarded
    def open_runs(self, kind: str | None = None) -> list[RunRecord]:
        """Unfinished runs, newest first (the wizard's "resume site X")."""
        where, params = "finished_at IS NULL", ()
        if kind is not None:
            where, params = where + " AND kind = ?", (kind,)
        rows = self._conn().execute(f"SELECT {_RUN_COLS} FROM commission_runs WHERE {where} "
                                    "ORDER BY updated_at DESC, id DESC", params).fetchall()
        return [self._run(r) for r in rows]

    @guarded
    def find_run(self, kind: str, site: str, out_dir: str = "") -> RunRecord | None:
        """The newest unfinished run with this key, or None."""
        row = self._conn().execute(
            f"SELECT {_RUN_COLS} FROM commission_runs WHERE kind = ? AND site = ? AND out_dir = ? "
            "AND finished_at IS NULL ORDER BY id DESC LIMIT 1", (kind, site, out_dir)).fetchone()
        return self._run(row) if row else None

    @guarded
    def run(self, run_id: int) -> RunRecord:
        row = self._conn().execute(f"SELECT {_RUN_COLS} FROM commission_runs WHERE id = ?",
                                   (int(run_id),)).fetchone()
        if row is None:
            raise StoreError(f"commissioning run {run_id} is not in {self.path}")
        return self._run(row)

    @guarded
    def begin_run(self, kind: str, site: str, out_dir: str = "") -> int:
        """A new run (any unfinished run with the same key is closed as abandoned)."""
        now = utc_now()
        with self._tx() as conn:
            conn.execute("UPDATE commission_runs SET finished_at = ?, state = json_set(state, "
                         "'$.abandoned', 1) WHERE kind = ? AND site = ? AND out_dir = ? AND "
                         "finished_at IS NULL", (now, kind, site, out_dir))
            cur = conn.execute("INSERT INTO commission_runs (kind, site, out_dir, started_at, "
                               "updated_at) VALUES (?, ?, ?, ?, ?)", (kind, site, out_dir, now, now))
            return int(cur.lastrowid)

    @guarded
    def mark_resumed(self, run_id: int) -> None:
        with self._tx() as conn:
            conn.execute("UPDATE commission_runs SET resumed = resumed + 1, updated_at = ? "
                         "WHERE id = ?", (utc_now(), int(run_id)))

    @guarded
    def save_run_state(self, run_id: int, step: int, state: Mapping[str, Any]) -> None:
        """The step reached and the run's state document (one transaction)."""
        with self._tx() as conn:
            conn.execute("UPDATE commission_runs SET step = ?, state = ?, updated_at = ? "
                         "WHERE id = ?", (int(step), to_json(dict(state)), utc_now(), int(run_id)))

    @guarded
    def finish_run(self, run_id: int) -> None:
        with self._tx() as conn:
            conn.execute("UPDATE commission_runs SET finished_at = ?, updated_at = ? WHERE id = ?",
                         (utc_now(), utc_now(), int(run_id)))

    @guarded
    def put_item(self, run_id: int, kind: str, name: str, meta: Mapping[str, Any] | None = None,
                 arrays: Mapping[str, np.ndarray] | None = None) -> None:
        """Store (or replace) one finished item of a run."""
        blob = _pack(arrays)
        with self._tx() as conn:
            seq = conn.execute("SELECT COALESCE(MAX(seq), 0) + 1 FROM commission_items WHERE "
                               "run_id = ?", (int(run_id),)).fetchone()[0]
            conn.execute("INSERT OR REPLACE INTO commission_items (run_id, kind, name, seq, meta, "
                         "data, recorded_at) VALUES (?, ?, ?, ?, ?, ?, ?)",
                         (int(run_id), kind, name, int(seq), to_json(dict(meta or {})), blob,
                          utc_now()))
            conn.execute("UPDATE commission_runs SET updated_at = ? WHERE id = ?",
                         (utc_now(), int(run_id)))

    @guarded
    def delete_items(self, run_id: int, kind: str) -> None:
        with self._tx() as conn:
            conn.execute("DELETE FROM commission_items WHERE run_id = ? AND kind = ?",
                         (int(run_id), kind))

    @guarded
    def items(self, run_id: int, kind: str | None = None) -> list[RunItem]:
        """The run's items in recording order (of one kind, or all)."""
        sql = "SELECT kind, name, seq, meta, data FROM commission_items WHERE run_id = ?"
        params: tuple = (int(run_id),)
        if kind is not None:
            sql, params = sql + " AND kind = ?", params + (kind,)
        rows = self._conn().execute(sql + " ORDER BY seq", params).fetchall()
        return [RunItem(r[0], r[1], int(r[2]), json.loads(r[3] or "{}"), _unpack(r[4]))
                for r in rows]
