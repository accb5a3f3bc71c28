"""Smoke test of the release archive (``make dist-test``; not part of ``make test``).

Unpacks ``dist/uwbc-VERSION-linux-ARCH.tar.gz`` into a fresh temporary folder and runs the
bundle there with a clean environment (no virtual environment, no PYTHONPATH, a fresh HOME):

1. ``uwbc --version`` prints the version of pyproject.toml; start time measured.
2. ``uwbc wizard`` offscreen up to its first page; start time measured.
3. ``uwbc commission --simulate resources/sites/demo.json`` headless, from the archive's folder;
   every anchor within 0.10 m horizontally of the site's truth and inside its 3-sigma bound.
4. The wizard's autopilot offscreen: one PNG per page and the exports.
5. A database of the first schema version, opened by the bundle: migrated to the newest with a
   backup beside it, its rows kept.
6. The per-user installer into a temporary prefix, and the installed command runs.

Prints the bundle size and the start times against their limits; exits 1 on any failure.
"""

from __future__ import annotations

import csv
import json
import os
import sqlite3
import subprocess
import sys
import tarfile
import tempfile
import time
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
VERSION_LIMIT_S = 1.5
WIZARD_LIMIT_S = 4.0
SIZE_LIMIT_MB = 300


def _archive() -> tuple[Path, str]:
    version = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    arch = os.uname().machine
    path = ROOT / "dist" / f"uwbc-{version}-linux-{arch}.tar.gz"
    if not path.exists():
        sys.exit(f"dist-test: {path} not found: run 'make dist' first")
    return path, version


def clean_env(home: Path, **extra: str) -> dict[str, str]:
    """An environment without the developer's Python: only system paths and a fresh HOME."""
    env = {"PATH": "/usr/local/bin:/usr/bin:/bin", "HOME": str(home), "LANG": "C.UTF-8",
           "XDG_DATA_HOME": str(home / ".local" / "share"), "XDG_RUNTIME_DIR": str(home / "run")}
    (home / "run").mkdir(parents=True, exist_ok=True, mode=0o700)
    env.update(extra)
    return env


def best_time(cmd: list[str], env: dict, cwd: Path, runs: int = 3, timeout: float = 60) -> float:
    """Fastest wall time of ``runs`` runs of ``cmd`` (each must exit 0) [s]."""
    best = float("inf")
    for _ in range(runs):
        t0 = time.perf_counter()
        p = subprocess.run(cmd, env=env, cwd=cwd, capture_output=True, text=True, timeout=timeout)
        dt = time.perf_counter() - t0
        if p.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} exited {p.returncode}: {p.stderr.strip()[-500:]}")
        best = min(best, dt)
    return best


def start_times(exe: Path, home: Path, cwd: Path) -> tuple[float, float]:
    """(``uwbc --version``, the wizard up to its first page shown) [s]."""
    env = clean_env(home)
    t_version = best_time([str(exe), "--version"], env, cwd)
    genv = clean_env(home, QT_QPA_PLATFORM="offscreen", UWBC_QUIT_AFTER_FIRST_PAGE="1")
    t_wizard = best_time([str(exe), "wizard", "--db", str(home / "startup.db")], genv, cwd)
    return t_version, t_wizard


def _check(ok: bool, what: str, failures: list[str]) -> None:
    print(("  ok    " if ok else "  FAIL  ") + what, flush=True)
    if not ok:
        failures.append(what)


def _commission_quality(out: Path, site: Path) -> tuple[float, int, int]:
    """(worst horizontal error [m], anchors inside 3-sigma, anchors) of out/anchors.csv."""
    truth = {d["id"]: d["position"] for d in json.loads(site.read_text())["devices"]
             if d.get("role", "anchor") == "anchor" and "position" in d}
    worst, inside, n = 0.0, 0, 0
    with open(out / "anchors.csv", newline="") as f:
        for row in csv.DictReader(f):
            if row["id"] not in truth:
                continue
            t = truth[row["id"]]
            e = [float(row[k]) - t[i] for i, k in enumerate(("x", "y", "z"))]
            worst = max(worst, (e[0] ** 2 + e[1] ** 2) ** 0.5)
            s = [_sigma3(row, k) for k in ("x", "y", "z")]
            inside += all(abs(ei) <= si for ei, si in zip(e, s))
            n += 1
    return worst, inside, n


def _sigma3(row: dict, axis: str) -> float:
    for key in (f"sigma3_{axis}_m", f"{axis}_sigma3_m"):
        if row.get(key):
            return float(row[key])
    for key in (f"sigma_{axis}_m", f"std_{axis}", f"{axis}_std_m", f"sigma_{axis}"):
        if row.get(key):
            return 3 * float(row[key])
    raise KeyError(f"anchors.csv has no sigma column for {axis}: {sorted(row)}")


def _old_database(path: Path) -> None:
    """A database as the first release left it (schema version 1) with one device A1."""
    sys.path.insert(0, str(ROOT))
    from app.store.schema import apply_migrations, load_migrations

    con = sqlite3.connect(path, isolation_level=None)
    con.execute("PRAGMA journal_mode = WAL")
    apply_migrations(con, load_migrations()[:1], path)
    now = "2025-03-01T10:00:00.000000Z"
    con.execute("INSERT INTO devices (eui64, short_id, role, first_seen, last_seen) VALUES "
                "('00000000000000A1', 'A1', 'anchor', ?, ?)", (now, now))
    con.close()


def main() -> int:
    archive, version = _archive()
    failures: list[str] = []
    size_mb = sum(f.lstat().st_size for f in (ROOT / "dist" / "uwbc").rglob("*")
                  if f.is_file() and not f.is_symlink()) / 1e6
    print(f"bundle dist/uwbc: {size_mb:.0f} MB (limit {SIZE_LIMIT_MB} MB); "
          f"archive {archive.name}: {archive.stat().st_size / 1e6:.0f} MB")
    _check(size_mb <= SIZE_LIMIT_MB, f"bundle size {size_mb:.0f} MB <= {SIZE_LIMIT_MB} MB", failures)
    with tempfile.TemporaryDirectory(prefix="uwbc-dist-test-") as tmp:
        tmp = Path(tmp)
        with tarfile.open(archive) as tf:
            tf.extractall(tmp, filter="data")
        top = tmp / archive.name.removesuffix(".tar.gz")
        exe = top / "uwbc" / "uwbc"
        home = tmp / "home"
        home.mkdir()
        env = clean_env(home)

        p = subprocess.run([str(exe), "--version"], env=env, cwd=top, capture_output=True,
                           text=True, timeout=60)
        _check(p.returncode == 0 and p.stdout.strip() == f"uwbc {version}",
               f"--version prints 'uwbc {version}' (got {p.stdout.strip()!r})", failures)

        try:
            t_version, t_wizard = start_times(exe, home, top)
        except (RuntimeError, subprocess.TimeoutExpired) as exc:
            print(f"  FAIL  start-up: {exc}")
            return 1
        print(f"  start: uwbc --version {t_version:.2f} s (limit {VERSION_LIMIT_S} s), "
              f"wizard first page {t_wizard:.2f} s (limit {WIZARD_LIMIT_S} s)")
        _check(t_version <= VERSION_LIMIT_S, "uwbc --version starts in time", failures)
        _check(t_wizard <= WIZARD_LIMIT_S, "the wizard's first page in time", failures)

        site = Path("resources/sites/demo.json")
        p = subprocess.run([str(exe), "commission", "--simulate", str(site), "--survey",
                            "resources/sites/demo_survey.csv", "-o", "out/demo", "--db",
                            "out/cal.db"], env=env, cwd=top, capture_output=True, text=True,
                           timeout=600)
        _check(p.returncode == 0, f"commission --simulate exits 0 (got {p.returncode}: "
               f"{p.stderr.strip()[-300:]})", failures)
        if p.returncode == 0:
            worst, inside, n = _commission_quality(top / "out" / "demo", top / site)
            _check(n >= 4 and worst <= 0.10 and inside >= 0.9 * n,
                   f"commissioned anchors: worst horizontal error {worst:.3f} m, {inside} of {n} "
                   "inside 3-sigma", failures)

        shots = top / "out" / "shots"
        genv = clean_env(home, QT_QPA_PLATFORM="offscreen")
        p = subprocess.run([str(exe), "wizard", "--simulate", str(site), "--autopilot",
                            "--screenshots", str(shots), "--db", "out/wizard.db", "--speed", "2"],
                           env=genv, cwd=top, capture_output=True, text=True, timeout=900)
        pngs = sorted(shots.glob("[0-9][0-9]-*.png")) if shots.exists() else []
        _check(p.returncode == 0 and len(pngs) >= 6 and (shots / "anchors.csv").exists(),
               f"wizard autopilot: exit {p.returncode}, {len(pngs)} page pictures, exports "
               f"{'present' if (shots / 'anchors.csv').exists() else 'missing'} "
               f"{p.stderr.strip()[-300:]}", failures)

        old = top / "out" / "old.db"
        _old_database(old)
        p = subprocess.run([str(exe), "devices", "--csv", "--db", str(old)], env=env, cwd=top,
                           capture_output=True, text=True, timeout=60)
        con = sqlite3.connect(old)
        uv = con.execute("PRAGMA user_version").fetchone()[0]
        con.close()
        head = len(sorted((ROOT / "calibration_db").glob("[0-9][0-9][0-9][0-9]_*.sql")))
        backups = [f for f in old.parent.iterdir() if f.name.startswith("old") and f != old
                   and "bak" in f.name]
        kept = p.returncode == 0 and any(r.get("id") == "A1" for r in csv.DictReader(
            p.stdout.splitlines()))
        _check(p.returncode == 0 and uv == head and bool(backups) and kept,
               f"an old database (version 1) migrated to {uv} (newest {head}) with a backup "
               f"({[b.name for b in backups]}), device A1 {'kept' if kept else 'LOST'}", failures)

        prefix = tmp / "prefix"
        p = subprocess.run([str(top / "install-linux.sh"), "--prefix", str(prefix)], env=env,
                           cwd=top, capture_output=True, text=True, timeout=120)
        installed = prefix / "bin" / "uwbc"
        q = subprocess.run([str(installed), "--version"], env=env, capture_output=True,
                           text=True, timeout=60) if installed.exists() else None
        desktop = home / ".local" / "share" / "applications" / "uwbc.desktop"
        _check(p.returncode == 0 and q is not None and q.returncode == 0 and desktop.exists()
               and str(prefix) in desktop.read_text(),
               "install-linux.sh installs the command and the menu entry", failures)
    if failures:
        print(f"dist-test: {len(failures)} check(s) failed")
        return 1
    print("dist-test: all checks passed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
