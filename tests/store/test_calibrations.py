"""Device calibrations: what is in force, history, defaults from the shipped file, bad values."""

import json

import pytest
from hypothesis import given
from hypothesis import strategies as st

from app.core.ranging import defaults as core_defaults
from app.errors import InputError
from app.resources import CALIBRATION_DB
from app.store import CalibrationStore, UwbConfig, normalize_eui64
from app.store.values import CHANNELS, DATA_RATES_KBPS, PREAMBLES, PRFS_MHZ

EUI = "70B3D5B1E0000001"
CH5 = {"channel": 5, "prf_mhz": 64, "preamble": 128, "data_rate_kbps": 6800}
CH2 = UwbConfig(2, 16, 1024, 110)


@pytest.fixture
def store(tmp_path):
    s = CalibrationStore(tmp_path / "cal.db")
    yield s
    s.close()


def test_shipped_defaults_in_the_database_equal_the_shipped_file(store):
    doc = json.loads((CALIBRATION_DB / "rssi_bias_defaults.json").read_text())
    for row in doc["coefficients"]:
        for channel in row["channels"]:
            cfg = UwbConfig(channel, row["prf_mhz"], 128, 6800)
            got = store.default_bias(cfg)
            assert (got.a1, got.a2, got.a3, got.a4) == (row["a1"], row["a2"], row["a3"], row["a4"])
            ref = core_defaults.default_bias(channel, row["prf_mhz"])
            assert (got.a1, got.a2, got.a3, got.a4) == (ref.a1, ref.a2, ref.a3, ref.a4)


def test_hw_delay_newest_local_measurement_is_in_force_older_is_history(store):
    store.upsert_device(EUI, short_id="A1", role="anchor", board="DWM1001-DEV")
    sid = store.begin_session(kind="hw-delay", site="Lab")
    first = store.record_hw_delay(EUI, CH5, 1.20, 0.04, method="3-device", site="Lab",
                                  session=sid, measured_at="2025-05-01T09:00:00Z")
    second = store.record_hw_delay(EUI, CH5, 1.35, 0.08, site="Lab",
                                   measured_at="2025-06-01T09:00:00Z")
    late_entry = store.record_hw_delay(EUI, CH5, 0.90, 0.01,
                                       measured_at="2025-04-01T09:00:00Z")
    cal = store.current_calibration(EUI, CH5)
    assert cal.hw_delay == second
    assert [r.uid for r in store.hw_delay_history(EUI, CH5)] == [second.uid, first.uid, late_entry.uid]
    assert first.session_uid == store.session(sid).uid and first.method == "3-device"
    assert cal.calibrated_at == "2025-06-01T09:00:00.000000Z"


def test_configurations_are_kept_apart(store):
    store.record_hw_delay(EUI, CH5, 1.0, 0.1)
    store.record_hw_delay(EUI, CH2, 2.0, 0.1)
    assert store.current_calibration(EUI, CH5).hw_delay.delay_ns == 1.0
    assert store.current_calibration(EUI, CH2.key).hw_delay.delay_ns == 2.0
    assert store.calibrated_configs(EUI) == sorted([UwbConfig.coerce(CH5).key, CH2.key])
    assert store.current_calibration(EUI, UwbConfig(7, 64, 128, 6800)).hw_delay is None


def test_bias_offset_only_uses_the_default_shape(store):
    store.record_bias(EUI, CH5, a4=-0.031, rms_m=0.012, n=400)
    c = store.current_calibration(EUI, CH5).coefficients
    d = store.default_bias(CH5)
    assert (c.a1, c.a2, c.a3) == (d.a1, d.a2, d.a3) and c.a4 == -0.031
    assert (c.shape_source, c.a4_source) == ("default", "device")
    bias = store.current_calibration(EUI, CH5).bias
    assert bias.uncertainty == pytest.approx(0.012 / 20)


def test_a_device_fit_of_all_four_coefficients_is_used_whole(store):
    fit = {"a1": -0.11, "a2": 0.1, "a3": 76.0, "a4": -0.02, "rms_m": 0.006, "n": 900}
    store.record_bias(EUI, CH5, **fit)  # rss-fit output, as is
    c = store.current_calibration(EUI, CH5).coefficients
    assert (c.a1, c.a2, c.a3, c.a4) == (-0.11, 0.1, 76.0, -0.02)
    assert c.shape_source == "device"


def test_unknown_device_gets_the_defaults_and_no_records(store):
    cal = store.current_calibration("0000000000000ABC", CH5)
    assert cal.hw_delay is cal.bias is cal.clock_absolute is cal.clock_relative is None
    assert cal.coefficients == store.default_bias(CH5)
    assert cal.calibrated_at is None


def test_clock_absolute_is_in_force_relative_is_a_time_and_temperature_history(store):
    store.record_clock_offset(EUI, 2.4, 0.05, kind="absolute", reference="FS725 rubidium",
                              temperature_c=25.0, measured_at="2025-01-10T10:00:00Z")
    rel = [store.record_clock_offset(EUI, 2.4 + 0.1 * k, 0.2, kind="relative", reference="A2",
                                     temperature_c=20.0 + 5 * k,
                                     measured_at=f"2025-02-0{k + 1}T10:00:00Z") for k in range(3)]
    cal = store.current_calibration(EUI, CH5)
    assert cal.clock_absolute.clock_ppm == 2.4 and cal.clock_absolute.reference == "FS725 rubidium"
    assert cal.clock_relative == rel[-1]
    history = store.clock_history(EUI, kind="relative")
    assert [(h.temperature_c, h.clock_ppm) for h in history] == [(30.0, 2.6), (25.0, 2.5), (20.0, 2.4)]
    assert len(store.clock_history(EUI)) == 4


def test_calibrations_survive_reopening(tmp_path):
    path = tmp_path / "cal.db"
    with CalibrationStore(path) as s:
        rec = s.record_hw_delay(EUI, CH5, 1.1, 0.02)
    with CalibrationStore(path) as s:
        assert s.current_calibration(EUI, CH5).hw_delay == rec


@pytest.mark.parametrize("call, message", [
    (lambda s: s.record_hw_delay(EUI, CH5, float("nan")), "delay_ns nan is impossible"),
    (lambda s: s.record_hw_delay(EUI, CH5, 5000.0), "delay_ns 5000.0 is impossible"),
    (lambda s: s.record_hw_delay(EUI, CH5, 1.0, -0.1), "std_ns -0.1 is impossible"),
    (lambda s: s.record_hw_delay(EUI, CH5, "fast"), "delay_ns 'fast' is not a number"),
    (lambda s: s.record_hw_delay("12:34", CH5, 1.0), "is not 16 hex digits"),
    (lambda s: s.record_hw_delay(EUI, {"channel": 6, "prf_mhz": 64, "preamble": 128,
                                       "data_rate_kbps": 6800}, 1.0), "channel 6 does not exist"),
    (lambda s: s.record_hw_delay(EUI, CH5, 1.0, session=42), "session 42 does not exist"),
    (lambda s: s.record_bias(EUI, CH5, a4=0.0, a1=-0.1), "a1, a2 and a3 together"),
    (lambda s: s.record_bias(EUI, CH5, a4=0.0, n=2.5), "not a whole number"),
    (lambda s: s.record_clock_offset(EUI, 250.0), "clock_ppm 250.0 is impossible"),
    (lambda s: s.record_clock_offset(EUI, 1.0, kind="drift"), "not absolute or relative"),
    (lambda s: s.record_clock_offset(EUI, 1.0, kind="relative"), "needs the reference"),
    (lambda s: s.record_clock_offset(EUI, 1.0, measured_at="yesterday"), "not an ISO 8601"),
])
def test_impossible_values_are_refused_and_nothing_is_written(store, call, message):
    with pytest.raises(InputError, match=message):
        call(store)
    assert store.hw_delay_history(EUI) == [] and store.bias_history(EUI) == []
    assert store.clock_history(EUI) == []


def test_upsert_keeps_what_is_not_given_and_tracks_first_and_last_seen(store):
    store.upsert_device(EUI, short_id="A1", role="anchor", board="DWM1001-DEV",
                        seen_at="2025-01-01T00:00:00Z")
    d = store.upsert_device(EUI.lower(), firmware="PANS 2.0", uwb_config=CH5,
                            seen_at="2025-03-01T00:00:00Z")
    assert (d.short_id, d.role, d.board, d.firmware) == ("A1", "anchor", "DWM1001-DEV", "PANS 2.0")
    assert d.uwb_config == "ch5-prf64-p128-6800kbps"
    assert (d.first_seen[:10], d.last_seen[:10]) == ("2025-01-01", "2025-03-01")
    with pytest.raises(InputError, match="role 'beacon'"):
        store.upsert_device(EUI, role="beacon")
    assert store.find_devices("A1") == [d]


@given(channel=st.sampled_from(CHANNELS), prf=st.sampled_from(PRFS_MHZ),
       preamble=st.sampled_from(PREAMBLES), rate=st.sampled_from(DATA_RATES_KBPS))
def test_uwb_config_key_round_trips(channel, prf, preamble, rate):
    cfg = UwbConfig(channel, prf, preamble, rate)
    assert UwbConfig.from_key(cfg.key) == cfg
    assert UwbConfig.coerce(cfg.as_dict()) == cfg


@given(raw=st.binary(min_size=8, max_size=8), sep=st.sampled_from(["", ":", "-"]),
       upper=st.booleans())
def test_eui64_spellings_normalise_to_16_upper_hex_digits(raw, sep, upper):
    text = sep.join(f"{b:02x}" for b in raw)
    text = text.upper() if upper else text
    assert normalize_eui64(text) == raw.hex().upper()
