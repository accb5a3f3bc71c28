"""Generated malformed and extreme inputs: >= 10,000 cases per input format.

Runs the checks of tests/hardening/fuzzing.py (exit 0 with a valid result or exit 2 with one
line, never a traceback) and reports, per format, the cases run, the slowest case and the
mean time per case as a ratio to a baseline measured in the same run (reading and checking
the unmodified valid document of that format), and the peak memory growth.
``UWBC_FUZZ_CASES`` changes the number of cases (default 10,000).

The cases run in this process (each command's ``main()``, no interpreter start per case).
A few cases per command-line format (``UWBC_FUZZ_E2E_CASES``, default 8) then run end to
end: ``python -m app ...`` in a subprocess, so the real exit status and stderr are checked
(logging set-up, interpreter exit, a traceback printed by Python itself).
"""

from __future__ import annotations

import os
import resource
import sys
import time

from hypothesis import HealthCheck, given, settings

from tests.hardening import fuzzing

CASES = int(os.environ.get("UWBC_FUZZ_CASES", "10000"))
E2E_CASES = int(os.environ.get("UWBC_FUZZ_E2E_CASES", "8"))
#: Formats whose check runs a command line (fuzzing.call_uwbc): also run end to end.
E2E_FORMATS = ("csv_pairs", "csv_rss_samples", "fleet_export", "heatmap_result", "result_json")
#: A case slower than this many baseline cases is reported (bounded time).
SLOW_RATIO = 2000.0


def _maxrss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _run(name: str, n: int, slow_s: float = float("inf")) -> tuple[int, float, float, list[str]]:
    """``n`` generated cases of one format: (cases, mean [s], slowest [s], failures).

    A case slower than ``slow_s`` is run twice more and counted at its fastest: on a shared
    machine a pause of the whole process is not the input's doing, a slow input is slow
    every time.
    """
    check = fuzzing.FORMATS[name][1]
    times: list[float] = []
    failures: list[str] = []

    @settings(max_examples=n, deadline=None, database=None, derandomize=False,
              suppress_health_check=list(HealthCheck), phases=("generate",))
    @given(case=fuzzing.strategy(name))
    def run(case):
        t0 = time.perf_counter()
        try:
            check(case)
        except AssertionError as exc:  # collected, not fatal: see every kind of failure
            if len(failures) < 5:
                failures.append(f"{type(exc).__name__}: {str(exc)[:300]}")
        except Exception as exc:  # noqa: BLE001 - a traceback the command let through
            if len(failures) < 5:
                failures.append(f"{type(exc).__name__}: {str(exc)[:300]} for {repr(case)[:200]}")
        dt = time.perf_counter() - t0
        for _ in range(2 if dt > slow_s else 0):
            t1 = time.perf_counter()
            try:
                check(case)
            except Exception:  # noqa: BLE001 - reported by the first run already
                pass
            dt = min(dt, time.perf_counter() - t1)
        if dt > slow_s and len(failures) < 5:
            failures.append(f"slow: {dt:.1f} s every time for {repr(case)[:200]}")
        times.append(dt)

    run()
    return len(times), sum(times) / max(len(times), 1), max(times, default=0.0), failures


def _call_in_subprocess(*args: object) -> tuple[int, str, str]:
    """``call_uwbc`` through a new interpreter: (exit status, stdout, stderr)."""
    from tests.helpers import run_uwbc

    proc = run_uwbc(*map(str, args), timeout=120)
    return proc.returncode, proc.stdout, proc.stderr


def _run_end_to_end(names: list[str]) -> int:
    """E2E_CASES generated cases per command-line format in subprocesses; returns failures."""
    bad = 0
    in_process = fuzzing.call_uwbc
    fuzzing.call_uwbc = _call_in_subprocess
    try:
        for name in names:
            if name not in E2E_FORMATS or E2E_CASES <= 0:
                continue
            t0 = time.perf_counter()
            n, _, worst, failures = _run(name, E2E_CASES)
            ok = not failures and n >= E2E_CASES
            bad += not ok
            print(f"{name + ' (cli)':<22}{n:>7}{'':>11}{'':>12}{'':>9}{'':>9}{worst * 1e3:>10.1f}"
                  f"{time.perf_counter() - t0:>8.0f}  {'ok' if ok else 'FAILED'}", flush=True)
            for f in failures:
                print(f"    {f}")
    finally:
        fuzzing.call_uwbc = in_process
    return bad


def _baseline(name: str) -> float:
    """Mean time of checking this format's valid document (same path, no mutation)."""
    base = {"result_json": fuzzing.fresh_result, "heatmap_result": fuzzing.fresh_result,
            "site_json": fuzzing._site_base, "fleet_export": fuzzing._fleet_base}
    check = fuzzing.FORMATS[name][1]
    if name in base:
        case = base[name]()
    elif name == "wire":
        from app.link import events as E  # noqa: F401 - registers the event messages
        from app.link.protocol import Ack
        from app.link.wire import Status

        case = Ack(1, 0, Status.OK).encode() * 4
    else:
        case = {"csv_pairs": "a,b,measured_m,true_m\n" + "".join(
                    ",".join(r) + "\n" for r in fuzzing.pairs_rows(rows_per_pair=3)),
                "csv_ranges": "from,to,range_m,std_m,rssi_dbm\n" + "".join(
                    ",".join(r) + "\n" for r in fuzzing.RANGES_ROWS),
                "csv_rss_samples": "rssi_dbm,measured_m,true_m\n" + "".join(
                    ",".join(r) + "\n" for r in fuzzing.RSS_ROWS),
                "survey": "id,x,y,z,std_m\n" + "".join(",".join(r) + "\n" for r in fuzzing.SURVEY_ROWS),
                "ports_file": "A1 /dev/ttyACM0\nA2 /dev/ttyACM1\n"}[name]
    reps = 5
    check(case)  # warm-up: imports and caches are not part of the baseline
    t0 = time.perf_counter()
    for _ in range(reps):
        check(case)
    return (time.perf_counter() - t0) / reps


def main() -> int:
    names = sorted(fuzzing.FORMATS)
    wanted = [a for a in sys.argv[1:] if a in names]
    bad = 0
    print(f"{'format':<22}{'cases':>7}{'mean/base':>11}{'worst/base':>12}{'mem +MB':>9}"
          f"{'ms/case':>9}{'worst ms':>10}{'wall s':>8}  result")
    for name in wanted or names:
        base = _baseline(name)
        rss0 = _maxrss_mb()
        t0 = time.perf_counter()
        n, mean, worst, failures = _run(name, CASES, SLOW_RATIO * base)
        wall_s = time.perf_counter() - t0
        grew = _maxrss_mb() - rss0
        ok = not failures and n >= CASES and worst / base < SLOW_RATIO
        bad += not ok
        print(f"{name:<22}{n:>7}{mean / base:>11.2f}{worst / base:>12.1f}{grew:>9.1f}"
              f"{mean * 1e3:>9.2f}{worst * 1e3:>10.1f}{wall_s:>8.0f}  "
              f"{'ok' if ok else 'FAILED'}", flush=True)
        for f in failures:
            print(f"    {f}")
    bad += _run_end_to_end(wanted or names)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
