"""The acceptance gate (app.core.site.acceptance) on synthetic halls: truth is the hall's layout.

A good survey passes; two swapped rows, a one-cell typo and a survey in centimetres are
named for what they are, on every seed.
"""

from __future__ import annotations

import numpy as np
import pytest

from tests.fixtures import scenarios
from app.core.site.acceptance import assess, survey_units
from app.core.topology.data import Survey
from app.core.topology.pipeline import SolveOptions, solve_topology

SEEDS = range(4)
#: Ranges per pair: a commissioning averages many (the demo: hundreds per link).
REPEATS = 10


def _solves(seed, xyz=None):
    sc = scenarios.hall(seed, nlos_fraction=0.05, survey="corners+heights", repeats=REPEATS)
    sv = sc.survey
    if xyz is not None:
        sv = Survey.from_rows(sv.ids, xyz, sv.std_m, source="survey.csv")
    opts = SolveOptions(sigma_uwb_m=sc.sigma_uwb_m)
    rel = solve_topology(sc.ranges, None, opts)
    try:
        al = solve_topology(sc.ranges, sv, opts)
    except ValueError:
        al = None
    return sc, sv, rel, al


@pytest.mark.parametrize("seed", SEEDS)
def test_a_good_survey_passes(seed):
    sc, sv, rel, al = _solves(seed)
    v = assess(sv, rel, al)
    assert v.ok, v.messages
    assert not v.rows and v.chi2_dof < 4


@pytest.mark.parametrize("seed", SEEDS)
def test_two_swapped_rows_are_named(seed):
    sc = scenarios.hall(seed, survey="corners+heights", repeats=REPEATS)
    rng = np.random.default_rng(seed)
    i, j = sorted(rng.choice(4, 2, replace=False))  # two of the fully surveyed corners
    xyz = sc.survey.xyz_m.copy()
    xyz[[i, j]] = xyz[[j, i]]
    _, sv, rel, al = _solves(seed, xyz)
    v = assess(sv, rel, al)
    assert not v.ok
    assert v.cause == "swap" and set(v.swapped) == {sv.ids[i], sv.ids[j]}
    assert {r.id for r in v.rows} == {sv.ids[i], sv.ids[j]}
    truth_gap = np.linalg.norm(sc.position(sv.ids[i]) - sc.position(sv.ids[j]))
    for r in v.rows:  # how far the row is from the truth it claims
        assert r.distance_m == pytest.approx(truth_gap, abs=0.1)
    assert any(f"rows {i + 1} ({sv.ids[i]}) and {j + 1} ({sv.ids[j]})" in m for m in v.messages)


#: Seeds of the one-cell typo cases: more than the others, since the rigid fit and the swap
#: test compete there (a height typo in a corner was once blamed on two swapped rows).
TYPO_SEEDS = range(6)


@pytest.mark.parametrize("seed", TYPO_SEEDS)
@pytest.mark.parametrize("axis, row", [(0, "corner"), (1, "corner"), (2, "corner"),
                                       (2, "height only")])
def test_a_one_cell_typo_names_the_row_and_the_column(seed, axis, row):
    sc = scenarios.hall(seed, survey="corners+heights", repeats=REPEATS)
    # the first four rows are the fully surveyed corners, the others heights only
    row = seed % 4 + (4 if row == "height only" else 0)
    xyz = sc.survey.xyz_m.copy()
    assert np.isfinite(xyz[row, axis])
    xyz[row, axis] += 1.0 if axis == 2 else 3.0
    _, sv, rel, al = _solves(seed, xyz)
    v = assess(sv, rel, al)
    assert not v.ok
    assert [r.id for r in v.rows] == [sv.ids[row]], v.messages
    assert v.cause == "typo" and not v.swapped
    expected = sc.position(sv.ids[row])[axis]
    assert v.rows[0].expected_m[axis] == pytest.approx(expected, abs=0.1)
    assert any(f"column '{'xyz'[axis]}'" in m for m in v.messages)


@pytest.mark.parametrize("seed", SEEDS)
def test_horizontal_centimetres_are_found_from_the_ranged_distances(seed):
    sc = scenarios.hall(seed, survey="corners+heights", repeats=REPEATS)
    xyz = sc.survey.xyz_m.copy()
    xyz[:, :2] *= 100.0  # heights in metres, x and y in cm: magnitudes alone are not enough
    assert survey_units(xyz) is None
    _, sv, rel, al = _solves(seed, xyz)
    v = assess(sv, rel, al)
    assert not v.ok and v.cause == "units" and v.unit == "cm"


@pytest.mark.parametrize("factor, unit", [(100.0, "cm"), (1000.0, "mm")])
def test_a_survey_in_cm_or_mm_is_named_from_the_magnitudes(factor, unit):
    sc = scenarios.hall(1, survey="corners+heights")
    u = survey_units(sc.survey.xyz_m * factor)
    assert u is not None and u.unit == unit
    np.testing.assert_allclose(u.converted_m, sc.survey.xyz_m, atol=1e-9)
    assert survey_units(sc.survey.xyz_m) is None


@pytest.mark.parametrize("seed", range(5))
def test_the_rigid_fit_recovers_a_known_motion_and_mirror(seed):
    """Noise-free rows moved by a known rotation and translation (mirrored for odd seeds),
    one row surveyed in z only: the fit puts every row on its surveyed coordinates."""
    from app.core.site import acceptance as acc

    rng = np.random.default_rng(seed)
    rel = rng.uniform(-15, 15, (6, 3))
    w = rng.normal(0, 1.0, 3)
    rot = acc._rotation(w)
    src = rel * np.array([1.0, 1.0, -1.0 if seed % 2 else 1.0])
    sv = src @ rot.T + rng.uniform(-40, 40, 3)
    sv[5, :2] = np.nan
    fit = acc._fit(rel, sv, np.full((6, 3), 0.02), np.ones(6, dtype=bool))
    ok = np.isfinite(sv)
    assert np.abs(fit.placed_m[ok] - sv[ok]).max() < 1e-8
    assert fit.cost < 1e-12
    # a rotation matrix of the Rodrigues formula is orthonormal with determinant +1
    assert np.allclose(rot @ rot.T, np.eye(3), atol=1e-12) and np.linalg.det(rot) > 0
