"""Result JSON: the INTERFACES keys, a lossless round trip, clear errors for bad files."""

import json

import numpy as np
import pytest

from tests.fixtures import scenarios
from app.core.topology.pipeline import SolveOptions, solve_topology
from app.core.topology.result_json import read_result, result_from_dict, result_to_dict, write_result
from app.errors import InputError


@pytest.fixture(scope="module")
def result():
    sc = scenarios.hall(12, nlos_fraction=0.05)
    return solve_topology(sc.ranges, sc.survey, SolveOptions(sigma_uwb_m=0.05))


def test_document_has_the_promised_keys(result):
    doc = result_to_dict(result)
    for key in ("devices", "outliers", "sigma_uwb_m", "warnings"):
        assert key in doc
    d = doc["devices"][0]
    assert {"id", "role", "position", "covariance", "surveyed"} <= set(d)
    assert len(d["position"]) == 3 and np.array(d["covariance"]).shape == (3, 3)
    o = doc["outliers"][0]
    assert {"from", "to", "range_m", "residual_m"} <= set(o)
    json.dumps(doc, allow_nan=False)         # strict JSON: NaN became null


def test_round_trip_keeps_positions_covariances_and_outliers(result, tmp_path):
    path = tmp_path / "r.json"
    write_result(path, result)
    back = read_result(path)
    assert back.ids == result.ids and back.roles == result.roles
    assert np.allclose(back.positions_m, result.positions_m, rtol=0, atol=1e-12)
    assert np.allclose(back.marginals_m2, result.marginals_m2, rtol=1e-12, atol=1e-18)
    assert np.allclose(back.anchor_cov_m2, result.anchor_cov_m2, rtol=1e-12, atol=1e-18)
    assert [(o.from_id, o.to_id) for o in back.outliers] == [(o.from_id, o.to_id)
                                                             for o in result.outliers]
    assert back.sigma_uwb_m == result.sigma_uwb_m and back.warnings == result.warnings


def test_minimal_document_from_another_tool_is_accepted(result):
    doc = result_to_dict(result)
    slim = {"devices": [{k: d[k] for k in ("id", "role", "position", "covariance", "surveyed")}
                        for d in doc["devices"]],
            "outliers": [], "sigma_uwb_m": 0.05, "warnings": []}
    back = result_from_dict(slim)
    k = back.anchor_ids.index(back.anchor_ids[1])
    assert np.allclose(back.anchor_cov_m2[3 * k:3 * k + 3, 3 * k:3 * k + 3],
                       back.marginal(back.anchor_ids[1]))


@pytest.mark.parametrize("text,msg", [
    ("{", "not valid JSON"),
    ("[]", "expected a JSON object"),
    ('{"devices": []}', "'devices' is missing or empty"),
    ('{"devices": [{"id": "A1", "role": "anchor", "position": [0, 0]}]}', "key 'covariance'"),
    ('{"devices": [{"id": "A1", "role": "boss", "position": [0,0,0], "covariance": [[1,0,0],[0,1,0],[0,0,1]]}]}', "role must be"),
    ('{"devices": [{"id": "A1", "role": "anchor", "position": [0,"x",0], "covariance": [[1,0,0],[0,1,0],[0,0,1]]}]}', "is not a number"),
])
def test_bad_result_files_are_named_errors(tmp_path, text, msg):
    p = tmp_path / "bad.json"
    p.write_text(text)
    with pytest.raises(InputError) as exc:
        read_result(p)
    assert str(p) in str(exc.value) and msg in str(exc.value)


def test_json_text_round_trip(result):
    from app.core.topology.result_json import result_from_json, result_to_json
    back = result_from_json(result_to_json(result))
    assert np.allclose(back.positions_m, result.positions_m, atol=1e-12)
    with pytest.raises(InputError, match="not valid JSON"):
        result_from_json("{", source="x.json")


def test_a_big_anchor_covariance_is_packed_exactly_and_read_back(result, tmp_path, monkeypatch):
    """Above PACK_ABOVE entries the joint anchor covariance is base64 float64 (version 2):
    the same values bit for bit, through the file and the schema check."""
    from app.core.topology import result_json as topology_io

    small = result_to_dict(result)
    assert small["version"] == 1 and isinstance(small["anchor_covariance"], list)
    monkeypatch.setattr(topology_io, "PACK_ABOVE", 0)
    doc = result_to_dict(result)
    packed = doc["anchor_covariance"]
    n = result.anchor_cov_m2.shape[0]
    assert doc["version"] == 2 and packed["encoding"] == "float64-le-base64"
    assert packed["shape"] == [n, n]
    path = tmp_path / "big.json"
    write_result(path, result)
    back = read_result(path)
    assert np.array_equal(back.anchor_cov_m2, result.anchor_cov_m2)
    assert np.array_equal(back.positions_m, result.positions_m)


def _packed_doc(result, monkeypatch):
    from app.core.topology import result_json as topology_io

    monkeypatch.setattr(topology_io, "PACK_ABOVE", 0)
    return result_to_dict(result)


@pytest.mark.parametrize("change, msg", [
    (lambda p, n: p.update(encoding="float32"), "encoding"),
    (lambda p, n: p.update(shape=[n, n + 1]), "shape"),
    (lambda p, n: p.update(data=p["data"][:-4]), "base64 text of"),
    (lambda p, n: p.update(data="!" * len(p["data"])), "not base64"),
])
def test_a_damaged_packed_covariance_is_a_named_error(result, monkeypatch, change, msg):
    doc = _packed_doc(result, monkeypatch)
    change(doc["anchor_covariance"], result.anchor_cov_m2.shape[0])
    with pytest.raises(InputError, match=f"r.json: anchor_covariance.*{msg}"):
        result_from_dict(doc, "r.json")


@pytest.mark.parametrize("edit, msg", [("asym", "not symmetric"), ("nan", "not a finite"),
                                       ("indefinite", "positive semi-definite")])
def test_a_packed_covariance_gets_the_same_checks_as_lists(result, monkeypatch, edit, msg):
    from app.core.topology.result_schema import pack_matrix

    doc = _packed_doc(result, monkeypatch)
    c = result.anchor_cov_m2.copy()
    n = c.shape[0]
    if edit == "asym":
        c[0, n - 1] += 1.0
    elif edit == "nan":
        c[1, 1] = np.nan
    else:
        c[0, 3] = c[3, 0] = 10.0
    doc["anchor_covariance"] = pack_matrix(c)
    with pytest.raises(InputError, match=f"anchor_covariance.*{msg}"):
        result_from_dict(doc, "r.json")


def test_a_version_newer_than_packed_is_refused(result):
    doc = result_to_dict(result)
    doc["version"] = 3
    with pytest.raises(InputError, match="newer than this uwbc reads"):
        result_from_dict(doc, "r.json")
