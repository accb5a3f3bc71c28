"""The acceptance gate from the command line: ``uwbc commission`` and ``uwbc solve``.

Truth: the demo site's survey (the positions the site file declares) and deliberate
mistakes in it: two rows swapped, one cell mistyped, the whole table in cm or mm.
"""

from __future__ import annotations

import csv
import json
import re

import numpy as np
import pytest

from tests.fixtures import scenarios
from app.resources import DEMO_SITE, DEMO_SURVEY
from tests.helpers import run_uwbc

FAST = ("--speed", "1.5", "--stop-seconds", "1.5", "--pair-exchanges", "40")


def _survey(path, change):
    with open(DEMO_SURVEY, newline="") as fh:
        rows = list(csv.reader(fh))
    change(rows)
    with open(path, "w", newline="") as fh:
        csv.writer(fh).writerows(rows)
    return path


@pytest.mark.parametrize("unit, factor", [("cm", 100), ("mm", 1000)])
def test_a_survey_in_cm_or_mm_is_refused_before_anything_is_recorded(tmp_path, unit, factor):
    def scale(rows):
        for r in rows[1:]:
            r[1:4] = [f"{float(v) * factor:g}" if v else "" for v in r[1:4]]

    db = tmp_path / "db.sqlite"
    proc = run_uwbc("commission", "--simulate", DEMO_SITE, "--survey",
                    _survey(tmp_path / "s.csv", scale), "-o", tmp_path / "out", "--db", db)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr
    assert f"typed in {unit}" in lines[0] and "s.csv" in lines[0]
    assert "A2 19.600,0.500,2.900" in lines[0]  # the converted values are suggested
    assert not db.exists()


def test_an_impossible_height_is_refused_naming_the_cell(tmp_path):
    def tall(rows):
        rows[3][3] = "250"  # A3's 2.5 m typed in centimetres

    proc = run_uwbc("commission", "--simulate", DEMO_SITE, "--survey",
                    _survey(tmp_path / "s.csv", tall), "-o", tmp_path / "out")
    assert proc.returncode == 2, proc.stderr
    assert "row 3 (line 4), column 'z'" in proc.stderr and "250 m" in proc.stderr


def test_swapped_rows_exit_1_naming_both(tmp_path):
    def swap(rows):
        rows[1][1:4], rows[3][1:4] = rows[3][1:4], rows[1][1:4]

    out = tmp_path / "out"
    # four tag stops: rows swapped by metres show just as well as with all ten
    proc = run_uwbc("commission", "--simulate", DEMO_SITE, "--survey",
                    _survey(tmp_path / "s.csv", swap), "-o", out, "--db", tmp_path / "db",
                    *FAST, "--stops", "1-4", timeout=240)
    assert proc.returncode == 1, proc.stderr[-2000:]
    last = proc.stderr.strip().splitlines()[-1]
    assert "rows 1 (A1) and 3 (A3) look swapped" in last
    doc = json.loads((out / "result.json").read_text())
    assert doc["acceptance"]["ok"] is False and set(doc["acceptance"]["swapped"]) == {"A1", "A3"}


def test_a_one_cell_typo_exits_1_naming_the_row(tmp_path):
    def typo(rows):
        rows[3][2] = "4.6"  # A3's y is 14.6

    proc = run_uwbc("commission", "--simulate", DEMO_SITE, "--survey",
                    _survey(tmp_path / "s.csv", typo), "-o", tmp_path / "out",
                    "--db", tmp_path / "db", *FAST, timeout=240)
    assert proc.returncode == 1, proc.stderr[-2000:]
    last = proc.stderr.strip().splitlines()[-1]
    assert "row 3 (line 4) (A3), column 'y': surveyed 4.600" in last
    # the site's true y, as the ranges place it (a few mm of range noise either way)
    m = re.search(r"the ranges put it at (-?[\d.]+)", last)
    assert m and abs(float(m.group(1)) - 14.6) < 0.02, last
    assert "A1" not in last and "A2" not in last and "A4" not in last


def _hall_files(folder, change=None):
    sc = scenarios.hall(4, nlos_fraction=0.05, survey="corners+heights", repeats=5)
    ranges = folder / "ranges.csv"
    with open(ranges, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["from", "to", "range_m"])
        ids = sc.ranges.device_ids
        for i, j, r in zip(sc.ranges.from_index, sc.ranges.to_index, sc.ranges.range_m):
            w.writerow([ids[i], ids[j], f"{r:.4f}"])
    xyz = sc.survey.xyz_m.copy()
    if change is not None:
        change(xyz)
    survey = folder / "survey.csv"
    with open(survey, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["id", "x", "y", "z", "std_m"])
        for d, p in zip(sc.survey.ids, xyz):
            w.writerow([d, *("" if np.isnan(v) else f"{v:.4f}" for v in p), "0.01"])
    return ranges, survey


def test_solve_uses_the_same_check(tmp_path):
    ranges, survey = _hall_files(tmp_path)
    good = run_uwbc("solve", ranges, "--survey", survey, "--tags", "T*", "-o", tmp_path / "r.json")
    assert good.returncode == 0, good.stderr
    assert json.loads((tmp_path / "r.json").read_text())["acceptance"]["ok"] is True

    def swap(xyz):
        xyz[[1, 3]] = xyz[[3, 1]]

    ranges, survey = _hall_files(tmp_path, swap)
    bad = run_uwbc("solve", ranges, "--survey", survey, "--tags", "T*", "-o", tmp_path / "b.json")
    assert bad.returncode == 1, bad.stderr
    assert "rows 2 (A2) and 4 (A4) look swapped" in bad.stderr
    assert json.loads((tmp_path / "b.json").read_text())["acceptance"]["ok"] is False

    ranges, survey = _hall_files(tmp_path, lambda xyz: xyz.__imul__(1000.0))
    mm = run_uwbc("solve", ranges, "--survey", survey, "--tags", "T*", "-o", tmp_path / "m.json")
    assert mm.returncode == 2 and "typed in mm" in mm.stderr
