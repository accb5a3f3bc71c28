"""Ranges and survey CSVs: parsing, checks with file/row/column messages, pair statistics."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.core.topology.data import Survey, pair_table, parse_ranges, parse_survey, read_ranges
from app.errors import InputError

GOOD = "from,to,range_m\nA1,A2,5.0\nA1,T1,3.0\nA2,T1,4.0\nA1,A2,5.2\n"


def test_ranges_parse_ids_tags_and_repeats():
    d = parse_ranges(GOOD, source="r.csv")
    assert d.device_ids == ("A1", "A2", "T1")
    assert d.is_tag.tolist() == [False, False, True]
    p = pair_table(d)
    assert p.size == 3
    k = [i for i in range(p.size) if {p.i[i], p.j[i]} == {0, 1}][0]
    assert p.count[k] == 2 and p.median_m[k] == pytest.approx(5.1)


def test_tags_glob_selects_tag_stops():
    d = parse_ranges("from,to,range_m\nX1,stop-1,3\nX2,stop-1,4\n", tags="stop-*")
    assert d.is_tag.tolist() == [False, True, False]


@pytest.mark.parametrize("cell,what", [("nan", "not a finite range"), ("-1.5", "must be positive"),
                                       ("0", "must be positive"), ("inf", "not a finite range")])
def test_impossible_ranges_name_row_line_and_column(cell, what):
    text = f"from,to,range_m\nA1,A2,5.0\nA1,T1,{cell}\n"
    with pytest.raises(InputError) as exc:
        parse_ranges(text, source="r.csv")
    msg = str(exc.value)
    assert "r.csv: row 2 (line 3), column 'range_m'" in msg and what in msg


def test_text_in_a_range_cell_is_reported_by_the_table_reader():
    with pytest.raises(InputError, match=r"r.csv: row 1 \(line 2\), column 'range_m'.*'five'"):
        parse_ranges("from,to,range_m\nA1,A2,five\n", source="r.csv")


def test_self_range_and_bad_std_are_rejected():
    with pytest.raises(InputError, match="to itself"):
        parse_ranges("from,to,range_m\nA1,A1,5\n", source="r.csv")
    with pytest.raises(InputError, match="column 'std_m'"):
        parse_ranges("from,to,range_m,std_m\nA1,A2,5,-0.1\n", source="r.csv")


def test_all_devices_tags_is_an_error():
    with pytest.raises(InputError, match="no anchors"):
        parse_ranges("from,to,range_m\nT1,T2,5\n")


def test_missing_file_is_input_error(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        read_ranges(tmp_path / "nope.csv")


def test_survey_partial_rows_and_checks():
    s = parse_survey("id,x,y,z,std_m\nA1,0,0,3,0.01\nA5,,,2.8,\n", source="s.csv")
    assert s.full_rows.tolist() == [True, False]
    assert np.isnan(s.xyz_m[1, :2]).all() and s.xyz_m[1, 2] == 2.8
    assert np.isnan(s.std_m[1])
    with pytest.raises(InputError, match="surveyed twice"):
        parse_survey("id,x,y,z\nA1,0,0,3\nA1,1,1,3\n", source="s.csv")
    with pytest.raises(InputError, match="none of x, y, z"):
        parse_survey("id,x,y,z\nA1,,,\n", source="s.csv")
    with pytest.raises(InputError, match=r"row 1 \(line 2\), column 'y': not a number"):
        parse_survey("id,x,y,z\nA1,0,nan,3\n", source="s.csv")
    with pytest.raises(InputError, match="column 'x'"):
        parse_survey("id,x,y,z\nA1,inf,0,3\n", source="s.csv")


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 3), st.floats(0.5, 30.0),
                          st.one_of(st.none(), st.floats(0.01, 0.5))), min_size=1, max_size=30),
       st.floats(0.01, 0.3))
def test_pair_mean_and_sigma_are_inverse_variance_weighted(rows, sigma):
    pairs = [("A1", "T1"), ("A2", "T1"), ("A1", "A2"), ("A3", "T1")]
    f = [pairs[k][0] for k, _, _ in rows]
    t = [pairs[k][1] for k, _, _ in rows]
    r = [v for _, v, _ in rows]
    s = [np.nan if e is None else e for _, _, e in rows]
    text = "from,to,range_m,std_m\n" + "".join(
        f"{a},{b},{v!r},{'' if np.isnan(e) else repr(e)}\n" for a, b, v, e in zip(f, t, r, s))
    d = parse_ranges(text)
    p = pair_table(d)
    mean, sig = p.mean_sigma(d, sigma)
    for k in range(p.size):
        ids = {d.device_ids[p.i[k]], d.device_ids[p.j[k]]}
        sel = [i for i in range(len(rows)) if {f[i], t[i]} == ids]
        w = np.array([1 / (sigma if np.isnan(s[i]) else s[i]) ** 2 for i in sel])
        v = np.array([r[i] for i in sel])
        assert mean[k] == pytest.approx((w * v).sum() / w.sum(), rel=1e-12)
        assert sig[k] == pytest.approx(1 / np.sqrt(w.sum()), rel=1e-12)
        assert p.count[k] == len(sel)


def test_survey_coordinates_lists_every_measured_cell_row_by_row():
    import math

    sv = Survey.from_rows(["A2", "A1"], np.array([[1.0, 2.0, 3.0], [np.nan, np.nan, 2.5]]),
                          [0.02, np.nan])
    dev, axis, value, std = sv.coordinates(["A1", "A2", "T1"], sigma_ga_m=0.01)
    assert list(dev) == [1, 1, 1, 0] and list(axis) == [0, 1, 2, 2]
    assert list(value) == [1.0, 2.0, 3.0, 2.5] and list(std) == [0.02, 0.02, 0.02, 0.01]
    assert math.isnan(sv.coordinates(["A1", "A2"])[3][3])
