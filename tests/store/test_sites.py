"""Sites: the demo site's devices and survey, and commissioning results, stored and read back."""

import json
import math

import pytest

from app.core.files.tables import Column, read_csv
from app.errors import InputError
from app.resources import DEMO_SITE, DEMO_SURVEY
from app.store import CalibrationStore


@pytest.fixture
def store(tmp_path):
    s = CalibrationStore(tmp_path / "cal.db")
    yield s
    s.close()


def demo_survey_rows():
    cols = [Column("id", "str"), Column("x", allow_empty=True), Column("y", allow_empty=True),
            Column("z", allow_empty=True), Column("std_m", required=False, allow_empty=True)]
    t = read_csv(DEMO_SURVEY, cols)
    rows = []
    for i in range(len(t)):
        row = {"id": t["id"][i]}
        for c in ("x", "y", "z", "std_m"):
            row[c] = None if c not in t or math.isnan(t[c][i]) else float(t[c][i])
        rows.append(row)
    return rows


def test_demo_site_and_survey_round_trip(store):
    doc = json.loads(DEMO_SITE.read_text())
    survey = demo_survey_rows()
    site = store.save_site(doc["name"], anchors=doc["devices"], survey=survey,
                           uwb_config=doc["uwb"])
    assert site.name == doc["name"] and site.uwb_config.startswith(f"ch{doc['uwb']['channel']}-")
    assert [a.id for a in site.anchors] == sorted(d["id"] for d in doc["devices"])
    by_id = {a.id: a for a in site.anchors}
    for d in doc["devices"]:
        a = by_id[d["id"]]
        assert a.role == d.get("role")
        if "position" in d:
            assert a.position == pytest.approx(tuple(d["position"]))
        extra = {k: v for k, v in d.items() if k not in ("id", "role", "position", "usb", "eui64")}
        assert a.meta == extra
    assert {p.id: (p.x, p.y, p.z, p.std_m) for p in site.survey} == {
        r["id"]: (r["x"], r["y"], r["z"], r["std_m"]) for r in survey}
    assert store.sites() == [doc["name"]]


def test_same_survey_is_not_stored_twice_a_changed_one_is(store):
    survey = [{"id": "A1", "x": 0.0, "y": 0.0, "z": 2.5, "std_m": 0.01},
              {"id": "A2", "x": None, "y": None, "z": 2.7, "std_m": None}]
    store.save_site("Hall", anchors=[{"id": "A1"}, {"id": "A2"}], survey=survey)
    store.save_site("Hall", survey=list(reversed(survey)))
    n = store._conn().execute("SELECT count(*) FROM surveys").fetchone()[0]
    assert n == 1
    survey[1]["z"] = 2.75
    site = store.save_site("Hall", survey=survey)
    assert store._conn().execute("SELECT count(*) FROM surveys").fetchone()[0] == 2
    assert site.survey[1].z == 2.75 and site.survey[1].x is None
    assert [a.id for a in site.anchors] == ["A1", "A2"], "saving a survey keeps the devices"


def test_site_devices_with_an_eui_link_to_the_fleet(store):
    store.save_site("Hall", anchors=[{"id": "A7", "role": "anchor", "eui64": "00:11:22:33:44:55:66:77",
                                      "usb": True}])
    (dev,) = store.devices()
    assert (dev.eui64, dev.short_id, dev.role) == ("0011223344556677", "A7", "anchor")
    assert store.site("Hall").anchors[0].eui64 == "0011223344556677"
    assert store.site("Nowhere") is None


def test_commissioning_result_round_trips_positions_and_covariances(store):
    result = {
        "devices": [
            {"id": "A1", "role": "anchor", "position": [0.0, 0.0, 2.5],
             "covariance": [[1e-4, 0, 0], [0, 1e-4, 0], [0, 0, 1e-4]], "surveyed": True},
            {"id": "A5", "role": "anchor", "position": [10.2, 7.9, 2.61],
             "covariance": [[4e-4, 1e-5, -2e-5], [1e-5 + 1e-12, 5e-4, 3e-5], [-2e-5, 3e-5, 0.02]],
             "surveyed": False},
            {"id": "T1", "role": "tag", "position": [4.0, 3.0, 1.0], "covariance": None}],
        "outliers": [{"from": "A1", "to": "A5", "range_m": 13.9, "residual_m": 0.6}],
        "sigma_uwb_m": 0.05, "warnings": ["surveyed anchors nearly coplanar"]}
    sid = store.begin_session(kind="commission", site="Hall")
    stored = store.save_commissioning("Hall", result, session=sid)
    assert stored.sigma_uwb_m == 0.05 and stored.warnings == ("surveyed anchors nearly coplanar",)
    assert stored.session_uid == store.session(sid).uid
    assert stored.result == result
    a5 = {d.id: d for d in stored.devices}["A5"]
    assert a5.position == (10.2, 7.9, 2.61) and not a5.surveyed
    cov = result["devices"][1]["covariance"]
    for i in range(3):
        for j in range(3):
            assert a5.covariance[i][j] == pytest.approx((cov[i][j] + cov[j][i]) / 2, abs=1e-15)
    assert {d.id: d for d in stored.devices}["T1"].covariance == ()
    store.save_commissioning("Hall", {**result, "sigma_uwb_m": 0.04})
    assert store.latest_commissioning("Hall").sigma_uwb_m == 0.04
    assert len(store.commissioning_results("Hall")) == 2


@pytest.mark.parametrize("device, message", [
    ({"id": "A1", "position": [0, 0]}, "not three finite numbers"),
    ({"id": "A1", "position": [0, 0, "x"]}, "not three numbers"),
    ({"id": "A1", "position": [0, 0, 1], "covariance": [[1, 0], [0, 1]]}, "not 3 x 3"),
    ({"id": "A1", "position": [0, 0, 1], "covariance": [[1, 0.5, 0], [0, 1, 0], [0, 0, 1]]},
     "not symmetric"),
    ({"id": "A1", "position": [0, 0, 1], "covariance": [[-1, 0, 0], [0, 1, 0], [0, 0, 1]]},
     "negative variance"),
    ({"position": [0, 0, 1]}, "has no id"),
])
def test_bad_commissioning_results_are_refused_whole(store, device, message):
    with pytest.raises(InputError, match=message):
        store.save_commissioning("Hall", {"devices": [device]})
    assert store.commissioning_results("Hall") == []


def test_bad_site_input_is_refused(store):
    with pytest.raises(InputError, match="appears twice"):
        store.save_site("Hall", anchors=[{"id": "A1"}, {"id": "A1"}])
    with pytest.raises(InputError, match="survey of A1: z 'high' is not a number"):
        store.save_site("Hall", survey=[{"id": "A1", "z": "high"}])
    with pytest.raises(InputError, match="needs a name"):
        store.save_site("  ")
    assert store.sites() == []
