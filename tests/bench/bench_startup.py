"""Start-up of the frozen bundle (issue targets: ``uwbc --version`` <= 1.5 s, the wizard's
first page <= 4 s), against the same commands from the source tree in the same run.

The bundle is the one ``make dist`` left in dist/uwbc/; without it this benchmark says so
and measures the source tree only (``make dist`` first to measure the bundle). The wizard is
started offscreen with ``UWBC_QUIT_AFTER_FIRST_PAGE=1``: the time is from the process start to
its exit after the first page was painted, an upper bound of what the technician waits.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
BUNDLE = ROOT / "dist" / "uwbc" / "uwbc"
VERSION_TARGET_S = 1.5
WIZARD_TARGET_S = 4.0
RUNS = 3


def _best(cmd: list[str], env: dict, runs: int = RUNS) -> float:
    best = float("inf")
    for _ in range(runs):
        t0 = time.perf_counter()
        p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
        dt = time.perf_counter() - t0
        if p.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)}: exit {p.returncode}: {p.stderr.strip()[-300:]}")
        best = min(best, dt)
    return best


def _times(prefix: list[str], home: Path, env: dict) -> tuple[float, float]:
    t_version = _best([*prefix, "--version"], env)
    genv = {**env, "QT_QPA_PLATFORM": "offscreen", "UWBC_QUIT_AFTER_FIRST_PAGE": "1"}
    t_wizard = _best([*prefix, "wizard", "--db", str(home / "startup.db")], genv)
    return t_version, t_wizard


def main() -> int:
    with tempfile.TemporaryDirectory(prefix="uwbc-bench-startup-") as tmp:
        home = Path(tmp)
        env = {**os.environ, "HOME": str(home), "XDG_DATA_HOME": str(home / "data")}
        env.pop("DISPLAY", None)
        env.pop("WAYLAND_DISPLAY", None)
        src_v, src_w = _times([sys.executable, "-m", "app"], home, env)
        print(f"source tree:  uwbc --version {src_v:.2f} s, wizard first page {src_w:.2f} s")
        if not BUNDLE.exists():
            print("bundle: dist/uwbc/uwbc not built (make dist): frozen start-up not measured")
            return 0
        clean = {"PATH": "/usr/bin:/bin", "HOME": str(home), "XDG_DATA_HOME": str(home / "data"),
                 "LANG": "C.UTF-8"}
        b_v, b_w = _times([str(BUNDLE)], home, clean)
        size = sum(f.lstat().st_size for f in BUNDLE.parent.rglob("*")
                   if f.is_file() and not f.is_symlink()) / 1e6
        print(f"bundle:       uwbc --version {b_v:.2f} s (target <= {VERSION_TARGET_S} s, "
              f"x{src_v / b_v:.2f} the source tree), wizard first page {b_w:.2f} s "
              f"(target <= {WIZARD_TARGET_S} s, x{src_w / b_w:.2f}); size {size:.0f} MB (<= 300)")
        ok = b_v <= VERSION_TARGET_S and b_w <= WIZARD_TARGET_S and size <= 300
        return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
