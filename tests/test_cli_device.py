"""``uwbc twr``, ``uwbc hw-delay`` and ``uwbc rss-fit`` as a technician runs them."""

import csv
import itertools
import json

import numpy as np
import pytest

from app.core.ranging import twr

from tests.fixtures import synth
from app.core.ranging.constants import TICK_S
from app.core.ranging.timestamps import low_bits
from tests.helpers import run_uwbc

STAMPS = ("poll_tx", "poll_rx", "resp_tx", "resp_rx", "final_tx", "final_rx")


def _write(path, header, rows):
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        w.writerows(rows)
    return path


def _read(path):
    with path.open() as fh:
        return list(csv.DictReader(fh))


def _one_line_error(proc, *needles):
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


@pytest.fixture(scope="module")
def exchanges():
    rng = np.random.default_rng(4)
    # A1's 40-bit counter wraps 0.2 ms after the Poll of exchange 20 (t = 3.0 s), inside it
    phase = synth.WRAP_40 - (3.0 + 0.0002) * (1 + 3e-6) / TICK_S
    devs = (synth.SimDevice("A1", 3.0, 0.2, 0.3, phase), synth.SimDevice("A2", -2.0, 0.1, 0.2, 1e11))
    init, resp, start = synth.pair_schedule(2, [(0, 1)], 40, period_s=0.1)
    ex = synth.simulate_exchanges(devs, init, resp, np.full(40, 6.0), start, rng=rng, noise_m=0.02)
    assert ex.poll_tx[20] > synth.WRAP_40 - 1e8 and ex.resp_rx[20] < 1e8  # straddles the wrap
    return ex


def _exchange_rows(ex, stamps=None, drop_final=()):
    stamps = stamps or ex.stamps()
    rows = []
    for i in range(len(ex)):
        cells = [str(int(stamps[k][i])) for k in STAMPS]
        if i in drop_final:
            cells[4] = cells[5] = ""
        rows.append([ex.initiator[i], ex.responder[i], f"{ex.time_s[i]:.6f}", *cells, f"note{i}"])
    return rows


HEADER = ["initiator", "responder", "time_s", *STAMPS, "note"]


def test_twr_passes_columns_through_and_fills_what_each_row_allows(tmp_path, exchanges):
    src = _write(tmp_path / "ex.csv", HEADER, _exchange_rows(exchanges, drop_final={3, 7}))
    out = tmp_path / "out.csv"
    proc = run_uwbc("twr", src, "-o", out)
    assert proc.returncode == 0, proc.stderr
    rows = _read(out)
    assert list(rows[0])[: len(HEADER)] == HEADER
    assert [r["note"] for r in rows] == [f"note{i}" for i in range(40)]
    assert rows[3]["ds_twr_m"] == "" and rows[3]["ss_twr_m"] != ""
    assert rows[3]["ratio_source"] == "successive" and rows[4]["ratio_source"] == "final"
    ds = np.array([float(r["ds_twr_m"]) for i, r in enumerate(rows) if i not in (3, 7)])
    cfo = np.array([float(r["ss_twr_cfo_m"]) for r in rows])
    ss = np.array([float(r["ss_twr_m"]) for r in rows])
    ppm = np.array([float(r["responder_ppm"]) for r in rows])
    hw = 3e8 * 0.5 * (0.5 + 0.3) * 1e-9  # c (X_A + X_B) / 2
    assert abs(np.mean(ds) - 6.0 - hw) < 0.01
    assert abs(np.mean(cfo) - 6.0 - hw) < 0.01
    assert np.mean(np.abs(ss - 6.0 - hw)) > 0.2  # 5 ppm of clock difference uncorrected
    # roles alternate: A2 (-2 ppm) answers A1 (+3 ppm), then the other way round
    truth = ((1 + exchanges.ppm_b * 1e-6) / (1 + exchanges.ppm_a * 1e-6) - 1) * 1e6
    assert np.allclose(ppm, truth, atol=0.3) and np.ptp(truth) > 9


def test_twr_on_low_32_bits_matches_40_bits_and_the_width_can_be_forced(tmp_path, exchanges):
    full = _write(tmp_path / "full.csv", HEADER, _exchange_rows(exchanges))
    low = {k: low_bits(v, 32, signed=True) for k, v in exchanges.stamps().items()}
    low32 = _write(tmp_path / "low.csv", HEADER, _exchange_rows(exchanges, low))
    outs = {}
    for name, src, bits in (("40", full, "auto"), ("32", low32, "auto"), ("32f", low32, "32"),
                            ("40f", full, "40")):
        out = tmp_path / f"{name}.csv"
        proc = run_uwbc("-v", "twr", src, "-o", out, "--counter-bits", bits)
        assert proc.returncode == 0, proc.stderr
        outs[name] = _read(out)
    for col in ("ds_twr_m", "ss_twr_m", "ss_twr_cfo_m", "responder_ppm"):
        ref = [r[col] for r in outs["40"]]
        for name in ("32", "32f", "40f"):
            assert [r[col] for r in outs[name]] == ref, (name, col)
    proc = run_uwbc("twr", low32, "-o", tmp_path / "x.csv", "--counter-bits", "40")
    _one_line_error(proc, "low.csv: row ", "column 'poll_tx'", "is not a 40-bit timestamp")


def test_twr_speed_of_light_option_scales_every_range(tmp_path, exchanges):
    src = _write(tmp_path / "ex.csv", HEADER, _exchange_rows(exchanges))
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    assert run_uwbc("twr", src, "-o", a).returncode == 0
    assert run_uwbc("twr", src, "-o", b, "--speed-of-light", "299792458").returncode == 0
    ra = float(_read(a)[0]["ds_twr_m"])
    rb = float(_read(b)[0]["ds_twr_m"])
    assert rb / ra == pytest.approx(299792458 / 299702547, rel=1e-6)


def test_twr_bad_input_is_one_line_naming_file_row_and_column(tmp_path, exchanges):
    rows = _exchange_rows(exchanges)
    no_col = _write(tmp_path / "nocol.csv", [h for h in HEADER if h != "resp_tx"],
                    [r[:5] + r[6:] for r in rows])
    _one_line_error(run_uwbc("twr", no_col, "-o", tmp_path / "o.csv"), "nocol.csv", "missing column 'resp_tx'")
    rows[4][4] = "12ab"
    text = _write(tmp_path / "text.csv", HEADER, rows)
    _one_line_error(run_uwbc("twr", text, "-o", tmp_path / "o.csv"),
                    "text.csv: row 5 (line 6), column 'poll_rx'", "'12ab' is not an integer")
    _one_line_error(run_uwbc("twr", tmp_path / "absent.csv", "-o", tmp_path / "o.csv"), "no such file")
    assert not (tmp_path / "o.csv").exists()


def _pair_rows(delays, links, rounds=60, seed=0, with_rssi=False):
    rng = np.random.default_rng(seed)
    devs = tuple(synth.SimDevice(k, float(rng.uniform(-4, 4)), 0.5 * x, 0.5 * x,
                                 float(rng.uniform(0, 2**40))) for k, x in delays.items())
    ids = list(delays)
    rows = []
    for k, (x, y, dist) in enumerate(links):
        init, resp, start = synth.pair_schedule(len(devs), [(ids.index(x), ids.index(y))], rounds,
                                                start_s=1.0 + 10 * k)
        ex = synth.simulate_exchanges(devs, init, resp, np.full(rounds, dist), start, rng=rng,
                                      noise_m=0.03, rsl_dbm=np.full(rounds, -88.0))
        iv = twr.exchange_intervals(ex.stamps(), 40)
        ds = twr.tof_to_m(twr.ds_twr_tof(iv.round_a, iv.reply_b, iv.reply_a, iv.round_b))
        for i in range(rounds):
            row = [ex.initiator[i], ex.responder[i], f"{ds[i]:.5f}", f"{dist:.3f}"]
            rows.append(row + ([f"{ex.rssi_dbm[i]:.2f}"] if with_rssi else []))
    return rows


DELAYS = {"A1": 0.42, "A2": -0.35, "A3": 0.81, "A4": -0.66}
LINKS = [(x, y, 9.0 + i) for i, (x, y) in enumerate(itertools.combinations(DELAYS, 2))]
PAIR_HEADER = ["a", "b", "measured_m", "true_m"]


def test_hw_delay_writes_delays_std_and_antenna_delay_register_values(tmp_path):
    src = _write(tmp_path / "pairs.csv", PAIR_HEADER, _pair_rows(DELAYS, LINKS))
    out, res = tmp_path / "delays.csv", tmp_path / "resid.csv"
    proc = run_uwbc("hw-delay", src, "-o", out, "--residuals", res)
    assert proc.returncode == 0, proc.stderr
    rows = {r["device"]: r for r in _read(out)}
    assert list(next(iter(rows.values())))[:4] == ["device", "delay_ns", "std_ns", "antenna_delay_ticks"]
    for dev, x in DELAYS.items():
        assert abs(float(rows[dev]["delay_ns"]) - x) < 0.05
        assert 0 < float(rows[dev]["std_ns"]) < 0.05
        est = float(rows[dev]["delay_ns"])
        assert int(rows[dev]["antenna_delay_ticks"]) == round(16436 + est * 1e-9 / TICK_S / 2)
    assert len(_read(res)) == 6
    other = tmp_path / "other.csv"
    assert run_uwbc("hw-delay", src, "-o", other, "--antenna-delay-base", "16000",
                    "--antenna-delay-split", "total").returncode == 0
    for r in _read(other):
        assert int(r["antenna_delay_ticks"]) == round(16000 + float(r["delay_ns"]) * 1e-9 / TICK_S)


def test_hw_delay_names_a_mistyped_distance_and_strict_makes_it_exit_1(tmp_path):
    rows = _pair_rows(DELAYS, [("A1", "A2", 2.5)] + LINKS[1:], seed=2)
    for r in rows:
        if {r[0], r[1]} == {"A1", "A2"}:
            r[3] = "5.200"
    src = _write(tmp_path / "pairs.csv", PAIR_HEADER, rows)
    out = tmp_path / "delays.csv"
    proc = run_uwbc("hw-delay", src, "-o", out)
    assert proc.returncode == 0
    assert "pair A1-A2 at 5.200 m" in proc.stderr and "probably 2.5" in proc.stderr
    out.unlink()
    proc = run_uwbc("hw-delay", src, "-o", out, "--strict")
    assert proc.returncode == 1
    assert proc.stderr.strip().splitlines()[-1].startswith("uwbc hw-delay: 1 pair distance(s) flagged: A1-A2")
    assert out.exists()  # the result is still written


def test_hw_delay_reference_identifies_anchor_tag_pairs(tmp_path):
    delays = {"A1": 0.3, "A2": -0.4, "T1": 0.7, "T2": 0.1}
    links = [("A1", "T1", 9.0), ("A1", "T2", 10.0), ("A2", "T1", 11.0), ("A2", "T2", 12.0)]
    src = _write(tmp_path / "pairs.csv", PAIR_HEADER, _pair_rows(delays, links))
    _one_line_error(run_uwbc("hw-delay", src, "-o", tmp_path / "d.csv"),
                    "pairs.csv", "not identifiable", "A1, A2 | T1, T2")
    proc = run_uwbc("hw-delay", src, "-o", tmp_path / "d.csv", "--reference", "A1=0.3")
    assert proc.returncode == 0, proc.stderr
    rows = {r["device"]: r for r in _read(tmp_path / "d.csv")}
    assert rows["A1"]["reference"] == "yes"
    assert all(abs(float(rows[d]["delay_ns"]) - x) < 0.05 for d, x in delays.items())
    _one_line_error(run_uwbc("hw-delay", src, "-o", tmp_path / "d.csv", "--reference", "A1"),
                    "--reference 'A1': expected ID=NS")


def test_hw_delay_bad_graphs_and_bad_cells_exit_2_with_one_line(tmp_path):
    two = _write(tmp_path / "two.csv", PAIR_HEADER, _pair_rows({"A1": 0.1, "A2": 0.2}, [("A1", "A2", 9.0)], 5))
    _one_line_error(run_uwbc("hw-delay", two, "-o", tmp_path / "d.csv"), "two.csv", "only 2 devices (A1, A2)")
    rows = _pair_rows(DELAYS, LINKS, 5)
    for r in rows:
        if r[1] == "A4":
            r[1] = "A4 "  # stripped: still the same device
    split = [r[:] for r in rows] + [["B1", "B2", "9.1", "9.0"], ["B2", "B3", "9.2", "9.0"],
                                    ["B3", "B1", "9.3", "9.0"]]
    disc = _write(tmp_path / "disc.csv", PAIR_HEADER, split)
    _one_line_error(run_uwbc("hw-delay", disc, "-o", tmp_path / "d.csv"),
                    "disc.csv", "2 separate groups", "{A1, A2, A3, A4}; {B1, B2, B3}")
    no_col = _write(tmp_path / "nocol.csv", ["a", "b", "measured_m"], [r[:3] for r in rows])
    _one_line_error(run_uwbc("hw-delay", no_col, "-o", tmp_path / "d.csv"), "missing column 'true_m'")
    rows[2][2] = "nine"
    text = _write(tmp_path / "text.csv", PAIR_HEADER, rows)
    _one_line_error(run_uwbc("hw-delay", text, "-o", tmp_path / "d.csv"),
                    "text.csv: row 3 (line 4), column 'measured_m'", "'nine' is not a number")
    rows[2][2] = "9.0"
    rows[5][1] = rows[5][0]
    self_pair = _write(tmp_path / "self.csv", PAIR_HEADER, rows)
    _one_line_error(run_uwbc("hw-delay", self_pair, "-o", tmp_path / "d.csv"),
                    "self.csv: row 6 (line 7), column 'b'", "paired with itself")
    assert not (tmp_path / "d.csv").exists()


def test_rss_fit_writes_the_coefficients_and_hw_delay_uses_their_shape(tmp_path):
    rng = np.random.default_rng(8)
    rssi = rng.uniform(-95, -62, 400)
    true = rng.uniform(2, 30, 400)
    bias = -0.1 * np.tanh(0.1 * (rssi + 76.0)) + 0.03
    samples = _write(tmp_path / "s.csv", ["rssi_dbm", "measured_m", "true_m"],
                     [[f"{r:.2f}", f"{t + b + rng.normal(0, 0.02):.4f}", f"{t:.3f}"]
                      for r, t, b in zip(rssi, true, bias)])
    out = tmp_path / "coeffs.json"
    proc = run_uwbc("rss-fit", samples, "-o", out, "--residuals", tmp_path / "r.csv")
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(out.read_text())
    resid = _read(tmp_path / "r.csv")
    assert len(resid) == 400 and list(resid[0]) == ["rssi_dbm", "error_m", "bias_m", "residual_m"]
    assert np.sqrt(np.mean([float(r["residual_m"]) ** 2 for r in resid])) == pytest.approx(doc["rms_m"], abs=1e-4)
    assert {"a1", "a2", "a3", "a4", "rms_m", "n"} <= set(doc)
    assert doc["n"] == 400 and doc["rms_m"] == pytest.approx(0.02, rel=0.2)
    grid = np.linspace(-95, -62, 20)
    fitted = doc["a1"] * np.tanh(doc["a2"] * (grid + doc["a3"])) + doc["a4"]
    assert np.max(np.abs(fitted - (-0.1 * np.tanh(0.1 * (grid + 76.0)) + 0.03))) < 0.01
    proc = run_uwbc("rss-fit", samples, "-o", tmp_path / "c2.json", "--max-rms-m", "0.01")
    assert proc.returncode == 1 and "exceeds --max-rms-m" in proc.stderr
    pairs = _write(tmp_path / "p.csv", PAIR_HEADER + ["rssi_dbm"], _pair_rows(DELAYS, LINKS, with_rssi=True))
    proc = run_uwbc("hw-delay", pairs, "-o", tmp_path / "d.csv", "--bias-coeffs", out)
    assert proc.returncode == 0, proc.stderr
    # the pairs carry no bias, so removing the fitted shape at -88 dBm shifts every delay alike
    shift = -(doc["a1"] * np.tanh(doc["a2"] * (-88.0 + doc["a3"]))) / 299702547 * 1e9
    for r in _read(tmp_path / "d.csv"):
        assert abs(float(r["delay_ns"]) - (DELAYS[r["device"]] + shift)) < 0.05


def test_rss_fit_bad_input(tmp_path):
    no_col = _write(tmp_path / "s.csv", ["rssi_dbm", "measured_m"], [["-80", "5"]])
    _one_line_error(run_uwbc("rss-fit", no_col, "-o", tmp_path / "c.json"), "missing column 'true_m'")
    narrow = _write(tmp_path / "n.csv", ["rssi_dbm", "measured_m", "true_m"],
                    [[f"{-80 - 0.1 * i:.1f}", "5.1", "5"] for i in range(10)])
    _one_line_error(run_uwbc("rss-fit", narrow, "-o", tmp_path / "c.json"), "n.csv", "spans only 0.9 dB")
    text = _write(tmp_path / "t.csv", ["rssi_dbm", "measured_m", "true_m"], [["-80", "5", "5"], ["loud", "5", "5"]])
    _one_line_error(run_uwbc("rss-fit", text, "-o", tmp_path / "c.json"),
                    "t.csv: row 2 (line 3), column 'rssi_dbm'", "'loud' is not a number")
    assert not (tmp_path / "c.json").exists()


def test_every_option_is_documented_in_help():
    for cmd, options in (("twr", ("--speed-of-light", "--counter-bits", "--clock-ratio", "--ratio-window",
                                  "--integer-tof")),
                         ("hw-delay", ("--reference", "--channel", "--prf", "--bias-coeffs", "--strict",
                                       "--partial", "--antenna-delay-base", "--antenna-delay-split",
                                       "--flag-sigma", "--residuals")),
                         ("rss-fit", ("--channel", "--prf", "--fix-shape", "--loss", "--max-rms-m"))):
        proc = run_uwbc(cmd, "--help")
        assert proc.returncode == 0
        for opt in options:
            assert opt in proc.stdout, (cmd, opt)


def test_hw_delay_warns_about_pairs_outside_the_linear_regime(tmp_path):
    rows = _pair_rows(DELAYS, LINKS, rounds=10, with_rssi=True)
    for r in rows:
        if {r[0], r[1]} == {"A2", "A3"}:
            r[4] = "-78.00"  # strong signal: the bias is not linear there
    src = _write(tmp_path / "p.csv", PAIR_HEADER + ["rssi_dbm"], rows)
    proc = run_uwbc("hw-delay", src, "-o", tmp_path / "d.csv")
    assert proc.returncode == 0
    assert "10 of 60 rows above -84 dBm" in proc.stderr and "pairs A2-A3 at" in proc.stderr
    proc = run_uwbc("hw-delay", src, "-o", tmp_path / "d.csv", "--strict")
    assert proc.returncode == 1 and "outside the linear regime" in proc.stderr
