"""The shipped tanh coefficients reproduce the published APS011 table they were fitted to."""

import numpy as np
import pytest

from app.core.ranging.defaults import band_of, default_bias, published_bias_table
from app.errors import InputError


@pytest.mark.parametrize("channel, prf", [(5, 16), (5, 64), (7, 16), (7, 64), (2, 64), (4, 16)])
def test_tanh_defaults_fit_the_published_table_within_8_mm_rms(channel, prf):
    rsl, bias = published_bias_table(channel, prf)
    c = default_bias(channel, prf)
    model = c.a1 * np.tanh(c.a2 * (rsl + c.a3)) + c.a4
    assert np.sqrt(np.mean((model - bias) ** 2)) < 0.008


def test_unknown_configuration_is_bad_input():
    assert band_of(3) == "500MHz" and band_of(7) == "900MHz"
    with pytest.raises(InputError, match="channel 6"):
        default_bias(6, 64)
    with pytest.raises(InputError, match="PRF 32"):
        default_bias(5, 32)
