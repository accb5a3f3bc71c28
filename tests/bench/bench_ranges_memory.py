"""Peak memory of reading a large ranges CSV: the row-by-row reader against the whole-text one.

Each reader runs in a fresh interpreter on the same generated file (``UWBC_RANGES_MB``
megabytes, default 60) and reports its peak resident set growth over an interpreter that
has imported the same modules (``ru_maxrss``). The baseline, measured in the same run, is the
whole-text reader the command used before (``read_csv`` of every cell, then
``RangeData.from_rows``). Printed: both peaks as ratios to the file size and to the arrays
returned, and the whole-text peak over the streaming one. The target: the streaming peak at
most 3x the arrays it returns (bounded by the rows, not the text).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

MEGABYTES = float(os.environ.get("UWBC_RANGES_MB", "60"))
#: The streaming reader's peak growth may be at most this many times its arrays.
TARGET_RATIO = 3.0

_CHILD = r"""
import json, resource, sys, time
from app.core.topology.data import RANGE_COLUMNS, RangeData, read_ranges
from app.core.files.tables import read_csv

def whole_text(path):
    t = read_csv(path, RANGE_COLUMNS, what="ranges")
    return RangeData.from_rows(t["from"], t["to"], t["range_m"], t["std_m"], t["rssi_dbm"],
                               source=t.path, lines=t.lines)

read = {"stream": read_ranges, "whole_text": whole_text}[sys.argv[1]]
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
t0 = time.perf_counter()
data = read(sys.argv[2])
seconds = time.perf_counter() - t0
grew = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before
arrays = sum(a.nbytes for a in (data.from_index, data.to_index, data.range_m, data.std_m,
                                data.rssi_dbm, data.lines))
print(json.dumps({"grew_kb": grew, "arrays": arrays, "rows": data.n_rows, "s": seconds}))
"""


def _write(path: Path, megabytes: float) -> int:
    rng = np.random.default_rng(7)
    target = int(megabytes * 1e6)
    rows = 0
    with path.open("w", encoding="utf-8") as fh:
        fh.write("from,to,range_m,std_m,rssi_dbm\n")
        while fh.tell() < target:
            r = rng.uniform(1.0, 40.0, 10_000)
            q = rng.uniform(-95.0, -70.0, 10_000)
            fh.write("".join(f"A{(rows + k) % 12},T{(rows + k) % 300},{r[k]:.4f},"
                             f"{'0.05' if k % 4 == 0 else ''},{q[k]:.1f}\n" for k in range(10_000)))
            rows += 10_000
    return rows


def _measure(kind: str, path: Path) -> dict:
    root = Path(__file__).resolve().parents[2]
    env = {**os.environ, "PYTHONPATH": str(root)}
    proc = subprocess.run([sys.executable, "-c", _CHILD, kind, str(path)], env=env,
                          capture_output=True, text=True, timeout=3600)
    if proc.returncode != 0:
        raise RuntimeError(f"{kind} reader failed: {proc.stderr[-500:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> int:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "ranges.csv"
        t0 = time.perf_counter()
        rows = _write(path, MEGABYTES)
        size = path.stat().st_size
        print(f"ranges CSV: {size / 1e6:.0f} MB, {rows} rows (written in "
              f"{time.perf_counter() - t0:.0f} s)")
        stream = _measure("stream", path)
        whole = _measure("whole_text", path)
    print(f"{'reader':<12}{'peak +MB':>10}{'/file':>8}{'/arrays':>9}{'s':>7}")
    for name, m in (("stream", stream), ("whole_text", whole)):
        grew = m["grew_kb"] * 1024
        print(f"{name:<12}{grew / 1e6:>10.0f}{grew / size:>8.2f}{grew / m['arrays']:>9.2f}"
              f"{m['s']:>7.1f}")
    ratio = whole["grew_kb"] / max(stream["grew_kb"], 1)
    bounded = stream["grew_kb"] * 1024 / stream["arrays"]
    ok = bounded <= TARGET_RATIO and stream["rows"] == whole["rows"] == rows
    print(f"whole-text peak / streaming peak: {ratio:.1f}x; streaming peak / arrays "
          f"{bounded:.2f} (target <= {TARGET_RATIO:g}): {'ok' if ok else 'MISSED'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
