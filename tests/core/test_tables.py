"""CSV reading: values parsed, and every kind of bad cell named by file, row and column."""

import numpy as np
import pytest
from hypothesis import given, strategies as st

from app.core.files.tables import Column, parse_csv, read_csv, write_csv
from app.errors import InputError

COLS = [Column("a", "int"), Column("b", "float"), Column("who", "str"),
        Column("z", "float", required=False, allow_empty=True)]


def test_parses_columns_and_keeps_extra_ones():
    t = parse_csv("a,b,who,z,extra\n1,2.5,A1,,x\n2.0,-3e-2,A2,1.5,y\n", COLS, source="f.csv")
    assert t["a"].dtype == np.int64 and list(t["a"]) == [1, 2]
    assert list(t["b"]) == [2.5, -0.03]
    assert list(t["who"]) == ["A1", "A2"]
    assert np.isnan(t["z"][0]) and t["z"][1] == 1.5
    assert list(t.missing["z"]) == [True, False]
    assert t.raw_column("extra") == ["x", "y"]
    assert list(t.lines) == [2, 3]


def test_large_integers_survive_exactly():
    big = (1 << 40) - 1
    t = parse_csv(f"a,b,who\n{big},0,x\n", COLS[:3])
    assert int(t["a"][0]) == big


@pytest.mark.parametrize("text, expected", [
    ("a,who\n1,x\n", "f.csv: missing column 'b' (the header has: a, who)"),
    ("a,b,who\n1,abc,x\n", "f.csv: row 1 (line 2), column 'b': 'abc' is not a number"),
    ("a,b,who\n1,2,x\n1.5,2,x\n", "f.csv: row 2 (line 3), column 'a': '1.5' is not an integer"),
    ("a,b,who\n1,,x\n", "f.csv: row 1 (line 2), column 'b': empty cell, a value is required"),
    ("a,b,who\n1,2\n", "f.csv: row 1 (line 2), column 'who': row has 2 cells, header has 3"),
    ("", "f.csv: empty file, expected a header row"),
    ("a,b,who\n", "f.csv: 0 rows, at least 1 needed"),
])
def test_bad_input_gives_one_clear_line(text, expected):
    with pytest.raises(InputError) as exc:
        parse_csv(text, COLS, source="f.csv")
    assert str(exc.value) == expected


def test_missing_file_and_binary_file(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        read_csv(tmp_path / "nope.csv", COLS)
    b = tmp_path / "bin.csv"
    b.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(InputError, match="not a text CSV"):
        read_csv(b, COLS)


def test_write_then_read_round_trip(tmp_path):
    out = tmp_path / "o.csv"
    n = write_csv(out, ["a", "b", "who"], [[1, "0.5", "A"], [2, "1.5", "B"]])
    assert n == 2
    t = read_csv(out, COLS[:3])
    assert list(t["a"]) == [1, 2] and list(t["b"]) == [0.5, 1.5]
    assert not list(tmp_path.glob(".*.tmp"))


@given(st.text(max_size=200))
def test_parser_never_crashes_on_arbitrary_text(text):
    try:
        parse_csv(text, COLS, source="f.csv")
    except InputError as exc:
        assert str(exc).startswith("f.csv")
