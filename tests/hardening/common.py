"""Inputs shared by the hardening tests: a solved result, pairs with known delays, a site."""

from __future__ import annotations

import copy
import json
from functools import lru_cache
from pathlib import Path

import numpy as np

from tests.helpers import ROOT

DEMO_SITE = ROOT / "resources" / "sites" / "demo.json"
DEMO_SURVEY = ROOT / "resources" / "sites" / "demo_survey.csv"
C_M_PER_NS = 0.299702547  # SPEED_OF_LIGHT_AIR_M_S * 1e-9, written out as the independent truth
TRUE_DELAYS_NS = {"A": 0.8, "B": -0.4, "C": 0.3, "D": -0.6}


@lru_cache(maxsize=1)
def result_doc() -> dict:
    """A real solve result (hall scenario, 8 anchors) as its JSON document."""
    from tests.fixtures import scenarios
    from app.core.topology.pipeline import SolveOptions, solve_topology
    from app.core.topology.result_json import result_to_dict

    sc = scenarios.hall(8, nlos_fraction=0.0)
    res = solve_topology(sc.ranges, sc.survey, SolveOptions(sigma_uwb_m=0.05))
    return json.loads(json.dumps(result_to_dict(res)))


def fresh_result() -> dict:
    return copy.deepcopy(result_doc())


def write_json(path: Path, doc) -> Path:
    path.write_text(json.dumps(doc), encoding="utf-8")
    return path


def pairs_rows(seed: int = 0, rows_per_pair: int = 20) -> list[list[str]]:
    """Pair rows a,b,measured_m,true_m from the delays of TRUE_DELAYS_NS (eq. 11), 2 cm noise."""
    rng = np.random.default_rng(seed)
    ids = list(TRUE_DELAYS_NS)
    out = []
    for i, a in enumerate(ids):
        for b in ids[i + 1:]:
            for true_m in (3.0, 7.5):
                shift = C_M_PER_NS * (TRUE_DELAYS_NS[a] + TRUE_DELAYS_NS[b]) / 2
                for _ in range(rows_per_pair):
                    out.append([a, b, f"{true_m + shift + rng.normal(0, 0.02):.4f}", f"{true_m:g}"])
    return out


def write_pairs(path: Path, rows) -> Path:
    path.write_text("a,b,measured_m,true_m\n" + "".join(",".join(r) + "\n" for r in rows),
                    encoding="utf-8")
    return path
