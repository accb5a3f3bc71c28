-- Migration 4: the progress of a commissioning, so a run killed at any moment resumes.
--
-- A commissioning run is keyed by what the technician typed again to resume it: the kind
-- (commission or wizard), the site and the output folder. ``step`` is the PageId reached,
-- ``state`` a JSON document (devices, calibrations in force, survey, solve summary).
-- Every finished piece of recording (one hardware-delay pair, one tag stop with the ranges
-- collected up to its end, the fitted delays, the clock offsets, the solve) is one item,
-- written in one transaction when it is complete: a resumed run skips what has an item.

CREATE TABLE commission_runs (
    id          INTEGER PRIMARY KEY,
    kind        TEXT NOT NULL,
    site        TEXT NOT NULL,
    out_dir     TEXT NOT NULL DEFAULT '',
    step        INTEGER NOT NULL DEFAULT 0,
    state       TEXT NOT NULL DEFAULT '{}',
    started_at  TEXT NOT NULL,
    updated_at  TEXT NOT NULL,
    finished_at TEXT,
    resumed     INTEGER NOT NULL DEFAULT 0
);
CREATE INDEX commission_runs_key ON commission_runs (kind, site, out_dir, finished_at);

CREATE TABLE commission_items (
    run_id      INTEGER NOT NULL REFERENCES commission_runs(id) ON DELETE CASCADE,
    kind        TEXT NOT NULL,              -- pair, stop, delays, clocks, solve, ...
    name        TEXT NOT NULL,              -- A1-A2, T1@3, ...
    seq         INTEGER NOT NULL,           -- order of recording within the run
    meta        TEXT NOT NULL DEFAULT '{}', -- JSON
    data        BLOB,                       -- numpy arrays (np.savez), or NULL
    recorded_at TEXT NOT NULL,
    PRIMARY KEY (run_id, kind, name)
);
