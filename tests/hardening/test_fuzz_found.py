"""Inputs the 10,000-case fuzz benchmark found (tests/bench/bench_fuzz.py), kept as tests."""

from __future__ import annotations

import json
import math

import pytest

from tests.helpers import call_uwbc, one_line_error

_RSS_HEAD = "rssi_dbm,measured_m,true_m\n"
_RSS_ROWS = "".join(f"{-70 - 2 * k},{3 + 0.02 * k:.3f},3\n" for k in range(10))


@pytest.mark.parametrize("text,args", [
    # two samples at 0 dBm, far outside the slope: the Jacobian is singular, std undefined
    (_RSS_HEAD + _RSS_ROWS + "1e-320,3.200,3\n1e-320,3.220,3\n", ()),
    (_RSS_HEAD + "-70,3.000,3\n", ("--fix-shape",)),  # one sample: no spread for a4's std
])
def test_rss_fit_with_an_undefined_uncertainty_is_one_line_naming_the_file(tmp_path, text, args):
    src = tmp_path / "samples.csv"
    src.write_text(text, encoding="utf-8")
    out = tmp_path / "coeffs.json"
    rc, _, err = call_uwbc("rss-fit", src, "-o", out, *args)
    assert rc == 2 and one_line_error(err) and str(src) in err, err
    assert not out.exists()


def test_rss_fit_of_well_spread_samples_still_writes_finite_uncertainties(tmp_path):
    src = tmp_path / "samples.csv"
    # errors from eq. 8 with a1=0.1, a2=0.1, a3=85, a4=0.02 over -100..-60 dBm
    rows = [(r, 0.1 * math.tanh(0.1 * (r + 85)) + 0.02) for r in range(-100, -59, 2)]
    src.write_text(_RSS_HEAD + "".join(f"{r},{5 + e:.5f},5\n" for r, e in rows), encoding="utf-8")
    out = tmp_path / "coeffs.json"
    rc, _, err = call_uwbc("rss-fit", src, "-o", out)
    assert rc == 0, err
    doc = json.loads(out.read_text())
    assert all(math.isfinite(v) and v >= 0 for v in doc["std"].values())
    assert abs(doc["a4"] - 0.02) < 0.01 and abs(doc["a3"] - 85) < 2
