"""``uwbc solve``, ``uwbc heatmap`` and ``uwbc export`` end to end, as a user runs them."""

import csv
import json
import math
import struct

import numpy as np
import pytest

from tests.fixtures import scenarios
from tests.helpers import run_uwbc


def _write_inputs(folder, seed=3, nlos=0.05, survey="corners"):
    sc = scenarios.hall(seed, nlos_fraction=nlos, survey=survey)
    rd = sc.ranges
    ranges = folder / "ranges.csv"
    with ranges.open("w") as fh:
        fh.write("from,to,range_m\n")
        for a, b, r in zip(rd.from_index, rd.to_index, rd.range_m):
            fh.write(f"{rd.device_ids[a]},{rd.device_ids[b]},{r:.4f}\n")
    surv = folder / "survey.csv"
    with surv.open("w") as fh:
        fh.write("id,x,y,z,std_m\n")
        for k, d in enumerate(sc.survey.ids):
            cells = ["" if np.isnan(v) else f"{v:.4f}" for v in sc.survey.xyz_m[k]]
            fh.write(f"{d},{','.join(cells)},0.01\n")
    return sc, ranges, surv


@pytest.fixture(scope="module")
def solved(tmp_path_factory):
    folder = tmp_path_factory.mktemp("solve")
    sc, ranges, surv = _write_inputs(folder, survey="corners+heights")
    out = folder / "result.json"
    proc = run_uwbc("solve", ranges, "--survey", surv, "--sigma-uwb", "0.05", "-o", out)
    assert proc.returncode == 0, proc.stderr
    return sc, folder, out, proc


def test_solve_writes_the_result_and_a_readable_summary(solved):
    sc, _, out, proc = solved
    doc = json.loads(out.read_text())
    assert not doc["relative"] and doc["sigma_uwb_m"] == 0.05
    ids = [d["id"] for d in doc["devices"]]
    for d in doc["devices"]:
        err = np.linalg.norm(np.array(d["position"]) - sc.position(d["id"]))
        assert err < 0.5
    assert set(ids) == set(sc.ids)
    found = {(o["from"], o["to"]) for o in doc["outliers"]}
    assert len(found & sc.nlos_pairs) >= len(sc.nlos_pairs) - 1
    assert "result written to" in proc.stdout and "A5" in proc.stdout


def test_heatmap_csv_and_not_covered_cells(solved):
    _, folder, out, _ = solved
    csv_path = folder / "map.csv"
    proc = run_uwbc("heatmap", out, "-o", csv_path, "--z", "1.0", "--step", "0.5",
                    "--bounds=-5,25,-5,20", "--radio-range", "9")
    assert proc.returncode == 0, proc.stderr
    rows = list(csv.DictReader(csv_path.read_text().splitlines()))
    assert list(rows[0]) == ["x", "y", "sigma3_m"]
    assert len(rows) == 61 * 51
    empty = [r for r in rows if r["sigma3_m"] == ""]
    assert empty and len(empty) < len(rows)
    vals = [float(r["sigma3_m"]) for r in rows if r["sigma3_m"]]
    assert min(vals) > 0


def test_heatmap_png_is_an_image(solved):
    _, folder, out, _ = solved
    png = folder / "map.png"
    proc = run_uwbc("heatmap", out, "-o", png, "--radio-range", "12")
    assert proc.returncode == 0, proc.stderr
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    w, h = struct.unpack(">II", data[16:24])
    assert w == 1100 and 300 < h < 1500


@pytest.mark.parametrize("fmt", ["csv", "json", "lps-yaml"])
def test_export_formats(solved, fmt):
    sc, folder, out, _ = solved
    dest = folder / f"anchors.{fmt}"
    proc = run_uwbc("export", out, "--format", fmt, "-o", dest)
    assert proc.returncode == 0, proc.stderr
    text = dest.read_text()
    anchors = [d for d in sc.ids if d.startswith("A")]
    result = json.loads(out.read_text())
    solved_at = {d["id"]: d["position"] for d in result["devices"]}
    if fmt == "csv":
        rows = list(csv.DictReader(text.splitlines()))
        assert list(rows[0]) == ["id", "x", "y", "z", "sigma_x", "sigma_y", "sigma_z",
                                 "sigma_level"]
        assert [r["id"] for r in rows] == sorted(anchors, key=lambda d: int(d[1:]))
        assert {r["sigma_level"] for r in rows} == {"1-sigma"}
        for r in rows:
            assert [float(r[k]) for k in "xyz"] == pytest.approx(solved_at[r["id"]], abs=1e-4)
    elif fmt == "json":
        doc = json.loads(text)
        assert [d["id"] for d in doc["devices"]] == anchors
    else:
        # integer anchor numbers 0-255, the labels in FILE_lps_ids.csv beside it, exactly
        # as the commissioning writes anchors.yaml and anchors_lps_ids.csv
        labels = {int(r["lps_id"]): r["label"] for r in csv.DictReader(
            (folder / "anchors_lps_ids.csv").read_text().splitlines())}
        assert sorted(labels.values()) == sorted(anchors) and set(labels) == set(range(len(anchors)))
        lines = [ln for ln in text.splitlines() if ln and not ln.startswith("#")]
        assert len(lines) == len(anchors)
        for ln in lines:
            key, rest = ln.split(":", 1)
            xyz = [float(v.split(":")[1]) for v in rest.strip().strip("{}").split(",")]
            assert xyz == pytest.approx(solved_at[labels[int(key)]], abs=1e-4)
        assert "anchors_lps_ids.csv" in proc.stdout


def test_relative_solve_without_survey(tmp_path):
    _, ranges, _ = _write_inputs(tmp_path, nlos=0.0)
    out = tmp_path / "rel.json"
    proc = run_uwbc("solve", ranges, "-o", out)
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(out.read_text())
    assert doc["relative"] is True and doc["sigma_uwb_estimated"] is True
    assert "relative" in doc["frame"]


def test_quality_check_fails_with_exit_1_and_keeps_the_result(tmp_path):
    """--max-sigma3 is the worst covered 3-sigma of the uncertainty map: the largest value of
    the map `uwbc heatmap` writes for the result, as in `uwbc commission`."""
    _, ranges, surv = _write_inputs(tmp_path)
    out = tmp_path / "r.json"
    assert run_uwbc("solve", ranges, "--survey", surv, "-o", out).returncode == 0
    assert run_uwbc("heatmap", out, "-o", tmp_path / "map.csv").returncode == 0
    with (tmp_path / "map.csv").open() as fh:
        cells = [float(r["sigma3_m"]) for r in csv.DictReader(fh) if r["sigma3_m"]]
    worst = max(v for v in cells if math.isfinite(v))
    ok = run_uwbc("solve", ranges, "--survey", surv, "--max-sigma3", f"{worst * 1.02:.6f}", "-o", out)
    assert ok.returncode == 0, ok.stderr
    proc = run_uwbc("solve", ranges, "--survey", surv, "--max-sigma3", f"{worst * 0.98:.6f}", "-o", out)
    assert proc.returncode == 1 and out.exists()
    last = proc.stderr.strip().splitlines()[-1]
    assert f"the worst covered 3-sigma error is {worst:.3f} m, above --max-sigma3" in last


def _one_line_error(proc, *parts):
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    for p in parts:
        assert p in lines[0], lines[0]


def test_bad_ranges_are_one_line_errors(tmp_path):
    good = "from,to,range_m\nA1,A2,5\nA1,T1,3\n"
    for cell, what in (("nan", "not a finite range"), ("-2.0", "must be positive")):
        p = tmp_path / f"r{what[:3]}.csv"
        p.write_text(good + f"A2,T1,{cell}\n")
        proc = run_uwbc("solve", p, "-o", tmp_path / "x.json")
        _one_line_error(proc, str(p), "row 3 (line 4)", "column 'range_m'", what)


def test_bad_surveys_are_one_line_errors(tmp_path):
    _, ranges, _ = _write_inputs(tmp_path, nlos=0.0)
    cases = {
        "unknown.csv": ("id,x,y,z\nA1,0,0,3\nA2,20,0,3\nA3,20,15,3\nZ9,0,15,3\n",
                        ["row 4 (line 5), column 'id'", "'Z9'"]),
        "three.csv": ("id,x,y,z\nA1,0,0,3\nA2,20,0,3\nA3,20,15,3\nA4,,,3\n",
                      ["at least 4"]),
        "line.csv": ("id,x,y,z\nA1,0,0,3\nA2,5,0,3\nA3,10,0,3\nA4,15,0,3\n",
                     ["lie on one line"]),
    }
    for name, (text, parts) in cases.items():
        p = tmp_path / name
        p.write_text(text)
        proc = run_uwbc("solve", ranges, "--survey", p, "-o", tmp_path / "x.json")
        _one_line_error(proc, str(p), *parts)


def test_bad_options_and_files_for_heatmap_and_export(solved, tmp_path):
    _, _, out, _ = solved
    _one_line_error(run_uwbc("heatmap", out, "-o", tmp_path / "m.txt"), "must end in .csv or .png")
    proc = run_uwbc("heatmap", out, "-o", tmp_path / "m.csv", "--bounds", "1,0,0,1")
    assert proc.returncode == 2 and "X0 < X1" in proc.stderr and "Traceback" not in proc.stderr
    _one_line_error(run_uwbc("export", tmp_path / "none.json", "--format", "csv", "-o",
                             tmp_path / "a.csv"), "no such file")
    proc = run_uwbc("solve", tmp_path / "x.csv", "--sigma-uwb", "-1", "-o", tmp_path / "y.json")
    assert proc.returncode == 2 and "positive distance" in proc.stderr


def test_help_documents_every_option():
    for cmd, opts in (("solve", ["--survey", "--sigma-uwb", "--sigma-ga", "--tags", "-o",
                                 "--range-offset", "--max-sigma3", "--reject-sigma"]),
                      ("heatmap", ["--z", "--step", "--bounds", "--radio-range", "-o"]),
                      ("export", ["--format", "-o", "lps-yaml"])):
        proc = run_uwbc(cmd, "--help")
        assert proc.returncode == 0
        for o in opts:
            assert o in proc.stdout, (cmd, o)
