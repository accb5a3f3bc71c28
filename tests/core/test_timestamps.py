"""Counter wrap arithmetic, counter-width choice and wrap counting with host times."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.core.ranging.constants import TICK_S, WRAP_32, WRAP_40
from app.core.ranging.timestamps import (choose_counter_bits, low_bits, out_of_range, unwrap_intervals,
                                 wrap_diff)
from app.errors import InputError


def test_difference_across_the_40_bit_wrap_is_the_true_interval():
    earlier = np.array([WRAP_40 - 1000, 5, WRAP_40 - 1])
    later = np.array([500, 1005, 0])
    assert wrap_diff(later, earlier, 40).tolist() == [1500, 1000, 1]


def test_signed_and_unsigned_32_bit_logs_give_the_same_differences():
    rng = np.random.default_rng(3)
    t40 = rng.integers(0, WRAP_40, 1000)
    dt = rng.integers(0, WRAP_32, 1000)
    later40 = (t40 + dt) % WRAP_40
    for signed in (False, True):
        a, b = low_bits(later40, 32, signed), low_bits(t40, 32, signed)
        if signed:
            assert a.min() < 0 and a.max() < (1 << 31)
        assert np.array_equal(wrap_diff(a, b, 32), dt)


def test_counter_width_choice_and_its_reason():
    neg = choose_counter_bits({"poll_tx": np.array([-5, 10])})
    assert neg.bits == 32 and "signed int32" in neg.reason
    big = choose_counter_bits({"poll_tx": np.array([WRAP_32 + 1, 3])})
    assert big.bits == 40 and "2^32" in big.reason
    small = choose_counter_bits({"poll_tx": np.array([1, WRAP_32 - 1])})
    assert small.bits == 32 and "below 2^32" in small.reason
    forced = choose_counter_bits({"poll_tx": np.array([1, 2])}, "40")
    assert forced.bits == 40 and "given" in forced.reason
    with pytest.raises(InputError, match="one counter"):
        choose_counter_bits({"a": np.array([-1]), "b": np.array([WRAP_32])})


def test_values_no_counter_can_hold_are_found():
    assert out_of_range(np.array([-1, 0, WRAP_40 - 1, WRAP_40]), 40).tolist() == [True, False, False, True]
    assert out_of_range(np.array([-(1 << 31) - 1, -(1 << 31), WRAP_32 - 1, WRAP_32]), 32).tolist() == \
        [True, False, False, True]


def test_host_time_counts_32_bit_wraps_and_refuses_ambiguous_ones():
    wrap_s = WRAP_32 * TICK_S  # 67 ms
    true_ticks = np.array([0.166, 0.5, 5.38]) / TICK_S
    mod = (true_ticks.astype(np.int64)) % WRAP_32
    host = np.array([0.166 - 0.02, 0.5 + 0.01, 5.38])  # host jitter well under half a wrap
    out, ok = unwrap_intervals(mod, 32, host)
    assert ok.all()
    assert np.allclose(out, true_ticks.astype(np.int64))
    # 0.49 wraps off: refused (the count is a coin toss)
    out, ok = unwrap_intervals(mod[:1], 32, np.array([0.166 + 0.49 * wrap_s]))
    assert not ok[0] and np.isnan(out[0])


def test_without_host_time_40_bit_intervals_are_taken_as_under_one_wrap_and_32_bit_refused():
    mod = np.array([10_000_000])
    out40, ok40 = unwrap_intervals(mod, 40)
    assert ok40[0] and out40[0] == 10_000_000
    out32, ok32 = unwrap_intervals(mod, 32)
    assert not ok32[0]


@settings(max_examples=200, deadline=None)
@given(interval_s=st.floats(0.001, 30.0), jitter=st.floats(-0.39, 0.39),
       bits=st.sampled_from([32, 40]), start=st.integers(0, WRAP_40 - 1))
def test_wrap_counting_recovers_any_interval_within_the_host_tolerance(interval_s, jitter, bits, start):
    wrap = 1 << bits
    ticks = int(round(interval_s / TICK_S))
    later, earlier = (start + ticks) % WRAP_40, start
    mod = wrap_diff(np.array([later]), np.array([earlier]), bits)
    host = interval_s + jitter * wrap * TICK_S
    out, ok = unwrap_intervals(mod, bits, np.array([host]))
    assert ok[0]
    assert out[0] == ticks
