"""Generated malformed and extreme inputs per format (a few hundred in all in ``make test``).

Every case ends with exit 0 and a result obeying the format's rules, or exit 2 with one line
naming the file; an uncaught exception (a traceback) fails the test. ``make bench`` runs the
same checks on >= 10,000 cases per format (tests/bench/bench_fuzz.py).
"""

from __future__ import annotations

import pytest
from hypothesis import HealthCheck, given, settings

from tests.hardening import fuzzing

#: Cases per format in the test suite (the benchmark runs 10,000).
EXAMPLES = {"heatmap_result": 25, "csv_rss_samples": 25, "fleet_export": 40, "csv_pairs": 40}


@pytest.mark.parametrize("name", sorted(fuzzing.FORMATS))
def test_generated_inputs_exit_0_with_a_valid_result_or_2_with_one_line(name):
    check = fuzzing.FORMATS[name][1]

    @settings(max_examples=EXAMPLES.get(name, 60), deadline=None, derandomize=True,
              database=None, suppress_health_check=list(HealthCheck))
    @given(case=fuzzing.strategy(name))
    def run(case):
        check(case)

    run()
