"""The paper's headline on simulated devices: calibration takes SS-TWR and DS-TWR to
mean <= 7 mm and 3-sigma <= 0.10 m (smaller sample than ``make bench``, same targets)."""

import numpy as np

from app.core.ranging import twr

from tests.fixtures import synth
from app.core.ranging.bias import bias_m
from app.core.ranging.constants import SPEED_OF_LIGHT_AIR_M_S as C
from app.core.ranging.defaults import BiasCoefficients
from app.core.ranging.devicecal import calibrate_devices
from tests.core import headline


def test_calibrated_ss_and_ds_twr_meet_the_paper_targets():
    h = headline.run(seed=11, cal_rounds=20, test_stations=250, test_rounds=16)
    for s in (h.calibrated_ss, h.calibrated_ds):
        assert s.n == 4000
        assert abs(s.mean_m) <= 0.007
        assert s.sigma3_m <= 0.10
    # uncalibrated: clock offsets wreck SS-TWR, delays and bias spread DS-TWR
    assert h.uncalibrated_ss.sigma3_m > 0.5
    assert h.uncalibrated_ds.sigma3_m > 0.2
    # the delays carry the published curve's offset from the fitted tanh (eq. 8's a4),
    # so they match the truth up to one common shift only
    truth = np.array([d.delay_ns for d in h.devices])
    est = np.array([h.calibration.delays_ns[d.id] for d in h.devices])
    assert np.std(est - truth) < 0.02


def test_joint_calibration_recovers_a_tanh_shape_and_the_delays():
    """When the true bias is itself a tanh, shape and delays come back (delays up to a4 / c)."""
    rng = np.random.default_rng(5)
    true_shape = BiasCoefficients(-0.11, 0.12, 77.0, 0.02)
    devs = synth.random_devices(4, rng)
    pairs = [(i, j) for i in range(4) for j in range(i + 1, 4)]
    a, b, m, t, r = [], [], [], [], []
    for k, (i, j) in enumerate(pairs):
        for d in np.geomspace(1.5, 28.0, 6):
            init, resp, start = synth.pair_schedule(4, [(i, j)], 30, start_s=1.0 + 100 * k + d)
            ex = synth.simulate_exchanges(devs, init, resp, np.full(30, d), start, rng=rng,
                                          bias=lambda rsl: bias_m(rsl, true_shape), noise_m=0.03)
            iv = twr.exchange_intervals(ex.stamps(), 40)
            m.append(twr.tof_to_m(twr.ds_twr_tof(iv.round_a, iv.reply_b, iv.reply_a, iv.round_b)))
            a += list(ex.initiator)
            b += list(ex.responder)
            t.append(ex.distance_m)
            r.append(ex.rssi_dbm)
    cal = calibrate_devices(a, b, np.concatenate(m), np.concatenate(t), np.concatenate(r))
    grid = np.linspace(-90, -62, 30)
    shape_err = (bias_m(grid, cal.shape) - bias_m(grid, true_shape))
    assert np.ptp(shape_err) < 0.01  # same shape up to a constant
    for dv in devs:
        assert abs(cal.delays_ns[dv.id] - (dv.delay_ns + true_shape.a4 / C * 1e9)) < 0.05
