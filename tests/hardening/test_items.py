"""Issue 13, one test per numbered item: each failed before the hardening and passes now."""

from __future__ import annotations

import csv
import json
import os
import sqlite3
import time

import numpy as np
import pytest

from tests.hardening.common import (DEMO_SITE, DEMO_SURVEY, TRUE_DELAYS_NS, fresh_result,
                                    pairs_rows, write_json, write_pairs)
from tests.helpers import call_uwbc, one_line_error


def _read_delays(path):
    with open(path, newline="", encoding="utf-8") as fh:
        return {r["device"]: r for r in csv.DictReader(fh)}


# --- 1: a mistyped or absurd measured_m -----------------------------------------------------
@pytest.mark.parametrize("bad", ["26064", "1e20", "1e308", "-3.1", "0"])
def test_1_physically_impossible_pair_row_is_refused_naming_row_and_column(tmp_path, bad):
    rows = pairs_rows()
    rows[17][2] = bad
    rc, out, err = call_uwbc("hw-delay", write_pairs(tmp_path / "p.csv", rows), "-o",
                             tmp_path / "d.csv", "--strict")
    assert rc == 2 and one_line_error(err), err
    assert "row 18" in err and "measured_m" in err
    assert not (tmp_path / "d.csv").exists()


def test_1_a_row_far_from_its_pair_is_left_out_and_named_and_delays_stay_right(tmp_path):
    rows = pairs_rows()
    good = call_uwbc("hw-delay", write_pairs(tmp_path / "g.csv", rows), "-o", tmp_path / "g_out.csv")
    assert good[0] == 0
    rows[5][2] = f"{float(rows[5][2]) + 0.6:.4f}"  # 26.064 typed 26.664: plausible, but wrong
    rc, out, err = call_uwbc("hw-delay", write_pairs(tmp_path / "p.csv", rows), "-o",
                             tmp_path / "d.csv")
    assert rc == 0
    delays = _read_delays(tmp_path / "d.csv")
    for dev, truth in TRUE_DELAYS_NS.items():
        assert abs(float(delays[dev]["delay_ns"]) - truth) < 0.05, (dev, delays[dev])
    strict = call_uwbc("hw-delay", tmp_path / "p.csv", "-o", tmp_path / "s.csv", "--strict")
    assert strict[0] == 1 and "row 6" in strict[2] and "left out" in strict[2]


def test_1_register_value_outside_16_bits_is_refused(tmp_path):
    rc, _, err = call_uwbc("hw-delay", write_pairs(tmp_path / "p.csv", pairs_rows()), "-o",
                           tmp_path / "d.csv", "--antenna-delay-base", "65535")
    assert rc == 2 and one_line_error(err) and "16-bit register" in err


# --- 3: ids are names, never paths ----------------------------------------------------------
@pytest.mark.parametrize("dev_id", ["../../x", "a/b", "..", ".hidden", "=cmd", "A\nB", "A B"])
def test_3_site_ids_with_path_or_control_characters_are_refused(tmp_path, dev_id):
    site = json.loads(DEMO_SITE.read_text())
    site["devices"][0]["id"] = dev_id
    rc, _, err = call_uwbc("simulate", write_json(tmp_path / "s.json", site), "--duration", "1")
    assert rc == 2 and one_line_error(err) and "devices[0].id" in err


def test_3_port_links_cannot_leave_their_folder(tmp_path):
    from app.errors import InputError
    from app.link.sim.simulator import port_link_path

    assert port_link_path(tmp_path, "A1") == tmp_path / "uwb-A1"
    for bad in ("../x", "a/../../b", "/etc/passwd"):
        with pytest.raises(InputError):
            port_link_path(tmp_path, bad)


@pytest.mark.parametrize("line", ["../../etc/x /dev/null", "A1/.. /dev/null", "A1 /dev/\x07tty"])
def test_3_ports_file_ids_and_paths_are_checked(tmp_path, line):
    pf = tmp_path / "ports.txt"
    pf.write_text(line + "\n")
    rc, _, err = call_uwbc("record", "--ports-file", pf, "--seconds", "1", "-o", tmp_path / "x.csv",
                           "--db", tmp_path / "db.sqlite")
    assert rc == 2 and one_line_error(err) and "line 1" in err
    assert not (tmp_path / "db.sqlite").exists()


# --- 4: an output equal to an input ---------------------------------------------------------
def _db(tmp_path):
    from app.store import CalibrationStore

    path = tmp_path / "cal.db"
    with CalibrationStore(path) as store:
        store.upsert_device("70B3D5B1E0000001", short_id="A1", role="anchor")
    return path, path.read_bytes()


def test_4_record_onto_the_database_is_refused_and_the_database_kept(tmp_path):
    db, before = _db(tmp_path)
    rc, _, err = call_uwbc("record", "loop://", "--seconds", "1", "-o", db, "--db", db)
    assert rc == 2 and one_line_error(err) and "same file" in err
    assert db.read_bytes() == before


def test_4_devices_export_onto_the_database_is_refused(tmp_path):
    db, before = _db(tmp_path)
    link = tmp_path / "link.db"
    link.symlink_to(db)
    for target in (db, link):
        rc, _, err = call_uwbc("devices", "--export", target, "--db", db)
        assert rc == 2 and one_line_error(err) and "same file" in err
    assert db.read_bytes() == before


def test_4_export_onto_its_result_is_refused(tmp_path):
    res = write_json(tmp_path / "r.json", fresh_result())
    before = res.read_bytes()
    for fmt in ("csv", "json", "lps-yaml"):
        rc, _, err = call_uwbc("export", res, "--format", fmt, "-o", res)
        assert rc == 2 and one_line_error(err)
    assert res.read_bytes() == before


# --- 5: covariances that made an SVD spin ---------------------------------------------------
@pytest.mark.parametrize("value", [1e308, "Infinity", "NaN", -5.0])
@pytest.mark.parametrize("command", [("export", "--format", "json", "-o", "out.json"),
                                     ("heatmap", "-o", "out.csv")])
def test_5_bad_covariance_is_refused_quickly(tmp_path, value, command):
    doc = fresh_result()
    doc["devices"][0]["covariance"][0][0] = 0.0
    text = json.dumps(doc).replace('"covariance": [[0.0', f'"covariance": [[{value}', 1)
    res = tmp_path / "r.json"
    res.write_text(text)
    t0 = time.process_time()
    rc, _, err = call_uwbc(command[0], res, *command[1:-1], tmp_path / command[-1])
    assert rc == 2 and one_line_error(err) and str(res) in err
    assert time.process_time() - t0 < 5.0  # refused at load, no SVD


def test_5_asymmetric_or_indefinite_anchor_covariance_is_refused(tmp_path):
    doc = fresh_result()
    n = len(doc["anchor_covariance"])
    doc["anchor_covariance"][0][n - 1] = 1.0  # not mirrored: asymmetric
    rc, _, err = call_uwbc("heatmap", write_json(tmp_path / "r.json", doc), "-o", tmp_path / "h.csv")
    assert rc == 2 and "anchor_covariance" in err and "symmetric" in err
    doc = fresh_result()
    doc["anchor_covariance"][0][3] = doc["anchor_covariance"][3][0] = 10.0  # |rho| >> 1
    rc, _, err = call_uwbc("heatmap", write_json(tmp_path / "r.json", doc), "-o", tmp_path / "h.csv")
    assert rc == 2 and "positive semi-definite" in err


# --- 6, 7: one atomic writer ----------------------------------------------------------------
def test_6_a_failing_png_write_keeps_the_old_png(tmp_path, monkeypatch):
    import app.core.files.outputs as outputs

    res = write_json(tmp_path / "r.json", fresh_result())
    png = tmp_path / "map.png"
    assert call_uwbc("heatmap", res, "-o", png, "--step", "1")[0] == 0
    before = png.read_bytes()
    assert before.startswith(b"\x89PNG")

    def full_disk(fd):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(outputs.os, "fsync", full_disk)
    rc, _, err = call_uwbc("heatmap", res, "-o", png, "--step", "0.5")
    assert rc == 2 and one_line_error(err) and "No space left" in err
    assert png.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["map.png", "r.json"]  # no temp left


def test_7_planted_symlinks_are_never_followed(tmp_path):
    from app.core.files.outputs import write_text

    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    out = tmp_path / "out.csv"
    for name in (f".{out.name}.tmp", f".{out.name}.partial", f".{out.name}.new"):
        (tmp_path / name).symlink_to(victim)
    write_text(out, "a,b\n")
    assert victim.read_text() == "keep me" and out.read_text() == "a,b\n"
    out.unlink()
    out.symlink_to(victim)  # the output itself a symlink: replaced, its target untouched
    write_text(out, "c\n")
    assert victim.read_text() == "keep me" and not out.is_symlink() and out.read_text() == "c\n"


def test_7_two_writers_of_one_output_never_share_a_temporary_file(tmp_path):
    from app.core.files.outputs import AtomicFile

    a, b = AtomicFile(tmp_path / "o.csv"), AtomicFile(tmp_path / "o.csv")
    assert a.tmp != b.tmp
    a.fh.write("first\n")
    b.fh.write("second\n")
    a.commit()
    assert (tmp_path / "o.csv").read_text() == "first\n"
    b.commit()
    assert (tmp_path / "o.csv").read_text() == "second\n"


# --- 8: record checks its output first and never drops what it recorded ---------------------
def test_8_record_onto_a_directory_fails_before_recording(tmp_path):
    (tmp_path / "out").mkdir()
    t0 = time.monotonic()
    rc, _, err = call_uwbc("record", "loop://", "--seconds", "60", "-o", tmp_path / "out",
                           "--db", tmp_path / "db.sqlite")
    assert rc == 2 and one_line_error(err) and "is a directory" in err
    assert time.monotonic() - t0 < 10 and not (tmp_path / "db.sqlite").exists()


def test_8_the_csv_is_written_even_when_the_journal_cannot_be_closed(tmp_path):
    from app.commands.record import _finish
    from app.link.recorder import CsvSpool

    spool = CsvSpool(tmp_path / "x.csv", inputs=[tmp_path / "db.sqlite"])
    spool({"initiator": "A1", "responder": "A2"})

    def locked():
        raise sqlite3.OperationalError("database is locked")

    with pytest.raises(sqlite3.OperationalError):
        _finish(locked, spool.finish, locked)
    rows = (tmp_path / "x.csv").read_text().splitlines()
    assert len(rows) == 2 and "A1" in rows[1]


# --- 9: formula injection -------------------------------------------------------------------
def test_9_devices_csv_neutralises_formula_cells(tmp_path):
    db, _ = _db(tmp_path)
    with sqlite3.connect(db) as conn:
        conn.execute("UPDATE devices SET short_id = ?, board = ?", ("=HYPERLINK(1)", "@SUM(A1)"))
    rc, out, _ = call_uwbc("devices", "--csv", "--db", db)
    assert rc == 0
    row = next(r for r in csv.DictReader(out.splitlines()))
    assert row["id"] == "'=HYPERLINK(1)"
    assert all(not v.startswith(("=", "+", "@", "\t", "\r")) for v in row.values() if v)


def test_9_every_csv_writer_neutralises_formula_text_and_keeps_numbers(tmp_path):
    from app.core.files.tables import write_csv

    write_csv(tmp_path / "o.csv", ["id", "v"], [["=1+2", "-1.5"], ["+x", "-3"], ["\tT", "@"]])
    with (tmp_path / "o.csv").open(encoding="utf-8", newline="") as fh:
        rows = list(csv.reader(fh))
    assert rows[1:] == [["'=1+2", "-1.5"], ["'+x", "-3"], ["'\tT", "'@"]]


# --- 10: one survey check for every command -------------------------------------------------
@pytest.mark.parametrize("unit,scale", [("mm", 1000.0)])
def test_10_solve_refuses_a_survey_in_mm_or_cm_like_commission(tmp_path, unit, scale):
    from tests.fixtures import scenarios
    from app.workflow.ranges import write_ranges_csv

    sc = scenarios.hall(8, nlos_fraction=0.0)
    ranges = tmp_path / "ranges.csv"
    write_ranges_csv(ranges, sc.ranges)
    survey = tmp_path / "survey.csv"
    s = sc.survey
    survey.write_text("id,x,y,z\n" + "".join(
        f"{i},{x * scale:.1f},{y * scale:.1f},{z * scale:.1f}\n" for i, (x, y, z) in zip(s.ids, s.xyz_m)
        if np.all(np.isfinite([x, y, z]))))
    rc, _, err = call_uwbc("solve", ranges, "--survey", survey, "-o", tmp_path / "r.json")
    assert rc == 2 and one_line_error(err) and str(survey) in err and "column" in err
    assert not (tmp_path / "r.json").exists()


# --- 11: tracebacks for wrong types, deep JSON, echoing ports, BLOBs ------------------------
@pytest.mark.parametrize("key,value", [
    ("anchor_ids", 5), ("outliers", 5), ("warnings", 5), ("dof", [1]), ("options", [1, 2]),
    ("unlocated", 5), ("survey_outliers", {"a": 1}), ("chi2", "x"), ("iterations", 1.5),
    ("relative", "yes"), ("frame", 3), ("sigma_uwb_m", 1e300), ("sigma_uwb_m", -0.1),
    ("outliers", [{"from": ["A1"], "to": "A2", "range_m": 1, "residual_m": 0.1}]),
    ("version", 99),
])
@pytest.mark.parametrize("command", ["export", "heatmap"])
def test_11_result_keys_of_the_wrong_type_are_one_line_errors(tmp_path, key, value, command):
    doc = fresh_result()
    doc[key] = value
    res = write_json(tmp_path / "r.json", doc)
    args = ("--format", "csv", "-o", tmp_path / "o.csv") if command == "export" else (
        "-o", tmp_path / "o.csv")
    rc, _, err = call_uwbc(command, res, *args)
    assert rc == 2 and one_line_error(err) and key in err and str(res) in err


@pytest.mark.parametrize("change", [
    lambda s: s["nlos"].append({"from": ["A1"], "to": "A2", "extra_m": 1}),
    lambda s: s["nlos"].append({"from": {"id": "A1"}, "to": "A2", "extra_m": 1}),
    lambda s: s.update(seed=float("inf")), lambda s: s.update(seed=float("nan")),
    lambda s: s.update(name="x" * 100_000), lambda s: s.update(name="a\u2028b"),
])
def test_11_site_values_of_the_wrong_type_are_one_line_errors(tmp_path, change):
    site = json.loads(DEMO_SITE.read_text())
    change(site)
    path = tmp_path / "s.json"
    path.write_text(json.dumps(site))  # NaN and Infinity written as the bare JSON words
    rc, _, err = call_uwbc("simulate", path, "--duration", "1")
    assert rc == 2 and one_line_error(err) and str(path) in err


def test_11_seed_1e400_is_refused(tmp_path):
    text = DEMO_SITE.read_text().replace('"seed": ', '"seed": 1e400, "x": ', 1)
    path = tmp_path / "s.json"
    path.write_text(text)
    rc, _, err = call_uwbc("simulate", path, "--duration", "1")
    assert rc == 2 and one_line_error(err) and "line" in err


@pytest.mark.parametrize("command", [
    ("export", "{f}", "--format", "csv", "-o", "{o}.csv"), ("heatmap", "{f}", "-o", "{o}.csv"),
    ("simulate", "{f}", "--duration", "1"), ("devices", "--import", "{f}", "--db", "{o}.db"),
    ("hw-delay", "{p}", "-o", "{o}.csv", "--bias-coeffs", "{f}"),
])
def test_11_json_nested_100000_levels_is_refused_by_every_reader(tmp_path, command):
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    pairs = tmp_path / "p.csv"
    pairs.write_text("a,b,measured_m,true_m,rssi_dbm\n" + "".join(
        ",".join(r) + ",-80\n" for r in pairs_rows()))
    args = [a.format(f=deep, o=tmp_path / "o", p=pairs) for a in command]
    rc, _, err = call_uwbc(*args)
    assert rc == 2 and one_line_error(err) and "nested deeper" in err


def test_11_record_on_an_echoing_port_is_a_link_error_not_a_traceback(tmp_path):
    rc, _, err = call_uwbc("record", "loop://", "--seconds", "1", "-o", tmp_path / "x.csv",
                           "--db", tmp_path / "db.sqlite")
    assert rc == 3 and one_line_error(err) and "loop://" in err
    assert not (tmp_path / "x.csv").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".partial")]


def test_11_devices_export_with_a_blob_in_short_id(tmp_path):
    db, _ = _db(tmp_path)
    with sqlite3.connect(db) as conn:
        conn.execute("UPDATE devices SET short_id = ?", (b"\x00\xffA",))
    rc, out, err = call_uwbc("devices", "--export", tmp_path / "e.json", "--db", db)
    assert rc == 0, err
    doc = json.loads((tmp_path / "e.json").read_text())
    assert doc["devices"][0]["short_id"] == "00ff41"
    assert call_uwbc("devices", "--csv", "--db", db)[0] == 0


# --- 12: options checked before any device is touched ---------------------------------------
@pytest.mark.parametrize("option", [("--heatmap-step", "0.001"), ("--stops", "1-2"),
                                    ("--stop-seconds", "1e9"), ("--timeout", "inf"),
                                    ("--stops", "1-99999999999")])
def test_12_impossible_commission_options_fail_before_anything_runs(tmp_path, option):
    t0 = time.monotonic()
    rc, _, err = call_uwbc("commission", "--simulate", DEMO_SITE, "--survey", DEMO_SURVEY,
                           "-o", tmp_path / "out", "--db", tmp_path / "db.sqlite", *option)
    assert rc == 2 and one_line_error(err) and option[0] in err
    assert time.monotonic() - t0 < 10
    assert not (tmp_path / "db.sqlite").exists()
    assert not list(tmp_path.glob("uwbc-site-*"))


# --- Low items ------------------------------------------------------------------------------
def test_low_lps_yaml_keys_read_back_as_the_ids():
    from app.core.files.outputs import lps_yaml, yaml_key

    for text in ("010", "1e3", "yes", "A1", "x:y", "a\u2028b", "tab\there", "q\"uote"):
        key = yaml_key(text)
        if key != text:  # quoted: a JSON string is a YAML double-quoted scalar
            assert json.loads(key) == text and "\n" not in key and "\u2028" not in key
    assert yaml_key("010") == '"010"' and yaml_key("A1") == "A1"
    assert lps_yaml(["010"], [(1, 2, 3)], "h").splitlines()[1].startswith('"010": ')


def test_low_input_sizes_are_capped_and_devices_are_not_read(tmp_path):
    rc, _, err = call_uwbc("solve", "/dev/zero", "-o", tmp_path / "r.json")
    assert rc == 2 and one_line_error(err) and "not a regular file" in err
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    rc, _, err = call_uwbc("export", fifo, "--format", "csv", "-o", tmp_path / "o.csv")
    assert rc == 2 and one_line_error(err)


@pytest.mark.parametrize("cell,column", [("1e308", "range_m"), ("nan", "range_m"),
                                         ("1e200", "std_m"), ("-0.1", "std_m"), ("1e308", "rssi_dbm")])
def test_low_absurd_range_rows_are_refused_naming_the_column(tmp_path, cell, column):
    from tests.fixtures import scenarios
    from app.workflow.ranges import write_ranges_csv

    sc = scenarios.hall(6, nlos_fraction=0.0)
    path = tmp_path / "ranges.csv"
    write_ranges_csv(path, sc.ranges)
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    if column not in header:
        header.append(column)
        lines = [",".join(header)] + [ln + "," for ln in lines[1:]]
    cells = lines[3].split(",")
    cells[header.index(column)] = cell
    lines[3] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")
    rc, _, err = call_uwbc("solve", path, "-o", tmp_path / "r.json")
    assert rc == 2 and one_line_error(err) and f"column '{column}'" in err and "row 3" in err


def test_low_record_seconds_has_an_upper_bound(tmp_path):
    rc, _, err = call_uwbc("record", "loop://", "--seconds", "1e12", "-o", tmp_path / "x.csv",
                           "--db", tmp_path / "db.sqlite")
    assert rc == 2 and one_line_error(err) and "--seconds" in err


def test_low_import_with_a_bad_role_names_the_file_not_the_database(tmp_path):
    db, before = _db(tmp_path)
    exp = tmp_path / "e.json"
    assert call_uwbc("devices", "--export", exp, "--db", db)[0] == 0
    doc = json.loads(exp.read_text())
    doc["devices"][0]["role"] = "boss"
    rc, _, err = call_uwbc("devices", "--import", write_json(exp, doc), "--db", db)
    assert rc == 2 and one_line_error(err) and str(exp) in err and "role" in err
    doc["devices"][0]["role"] = "anchor"
    doc["devices"][0]["short_id"] = "../../etc"
    rc, _, err = call_uwbc("devices", "--import", write_json(exp, doc), "--db", db)
    assert rc == 2 and one_line_error(err) and "short_id" in err


def test_low_an_imported_std_of_zero_does_not_win_a_conflict(tmp_path):
    from app.store import CalibrationStore

    db, _ = _db(tmp_path)
    with CalibrationStore(db) as store:
        store.record_hw_delay("70B3D5B1E0000001", "ch5-prf64-p128-6800kbps", 0.40, 0.02)
    exp = tmp_path / "e.json"
    assert call_uwbc("devices", "--export", exp, "--db", db)[0] == 0
    doc = json.loads(exp.read_text())
    rec = doc["devices"][0]["hw_delays"][0]
    rec.update(uid="other", delay_ns=5.0, std_ns=0.0, measured_at="2030-01-01T00:00:00Z")
    rc, out, err = call_uwbc("devices", "--import", write_json(exp, doc), "--db", db)
    assert rc == 0, err
    rc, out, _ = call_uwbc("devices", "--csv", "--db", db)
    row = next(csv.DictReader(out.splitlines()))
    assert abs(float(row["hw_delay_ns"]) - 0.40) < 1e-9, row
