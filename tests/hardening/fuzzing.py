"""Generated malformed and extreme inputs, one strategy and one check per input format.

Each ``check_<format>(case)`` feeds one generated case through the format's boundary (the
command's ``main()`` in this process where a command reads it) and asserts the promise of
INTERFACES: exit 0 with a result that satisfies the format's own rules, or exit 2 with one
line naming the file; never a traceback. ``tests/hardening/test_fuzz.py`` runs a few hundred
cases in ``make test``; ``tests/bench/bench_fuzz.py`` runs >= 10,000 per format.

The strategies start from a valid document and mutate it (a leaf replaced by an extreme
value or a value of another type, a key removed, a cell broken), so most cases reach deep
into the checks instead of failing at the first byte.
"""

from __future__ import annotations

import copy
import csv
import io
import json
import math
import tempfile
from pathlib import Path

from hypothesis import strategies as st

from app.core.files.ids import is_valid_id
from app.errors import InputError, ProtocolError
from tests.hardening.common import DEMO_SITE, fresh_result, pairs_rows
from tests.helpers import call_uwbc, one_line_error

# --- extreme values -------------------------------------------------------------------------
#: JSON number tokens written verbatim (NaN and Infinity are not JSON, 1e400 overflows).
RAW_TOKENS = ("NaN", "Infinity", "-Infinity", "1e400", "-1e400", "1e308", "-1e308", "1e-320",
              "0", "-0", "99999999999999999999999", "1.5", "-1")
TEXTS = ("", " ", "../../etc/passwd", "a/b", "..", "=1+2", "+cmd", "-x", "@SUM", "\tT", "\rR",
         "A\nB", "A\u2028B", "\x00", "\x7f", "x" * 5000, "010", "yes", "A1", "T1", "Ω")
NUMBERS = (0, -1, 1e308, -1e308, 1e-300, 2**64, -(2**63), 65536, 0.5, 1e154, -0.0)


class Raw:
    """A JSON token written as is (see :func:`dumps`)."""

    def __init__(self, token: str) -> None:
        self.token = token


def dumps(doc) -> str:
    """JSON text of ``doc`` where :class:`Raw` leaves become their token verbatim."""
    raws: list[str] = []

    def enc(v):
        if isinstance(v, Raw):
            raws.append(v.token)
            return f"\x01RAW{len(raws) - 1}\x01"
        if isinstance(v, dict):
            return {k: enc(x) for k, x in v.items()}
        if isinstance(v, list):
            return [enc(x) for x in v]
        return v

    text = json.dumps(enc(doc), allow_nan=True)
    for k, tok in enumerate(raws):
        text = text.replace(f'"\\u0001RAW{k}\\u0001"', tok)
    return text


def _deep(n: int):
    v: object = 1
    for _ in range(n):
        v = [v]
    return v


leaf_values = st.one_of(
    st.sampled_from(RAW_TOKENS).map(Raw), st.sampled_from(TEXTS), st.sampled_from(NUMBERS),
    st.none(), st.booleans(), st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(allow_nan=False, allow_infinity=False), st.text(max_size=20),
    st.just([]), st.just({}), st.just([1, 2]), st.just({"a": 1}),
    st.integers(min_value=30, max_value=300).map(_deep),  # deeper: test_items, 100,000 levels
).map(copy.deepcopy)  # a fresh object per case: a later mutation must not change a shared one


def _paths(doc, prefix=()):
    """Every (path, value) of a JSON document, containers included."""
    yield prefix, doc
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            yield from _paths(v, prefix + (i,))


@st.composite
def mutated_json(draw, base_factory, max_mutations: int = 3):
    """A valid document from ``base_factory()`` with 1..max_mutations leaves replaced/removed."""
    doc = base_factory()
    for _ in range(draw(st.integers(1, max_mutations))):
        paths = [p for p, _ in _paths(doc) if p]
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        parent = doc
        for k in path[:-1]:
            parent = parent[k]
        if draw(st.integers(0, 5)) == 0 and isinstance(parent, dict):
            parent.pop(path[-1], None)
        else:
            parent[path[-1]] = draw(leaf_values)
    return doc


# --- CSV ------------------------------------------------------------------------------------
cell_values = st.one_of(st.sampled_from(TEXTS), st.sampled_from(RAW_TOKENS),
                        st.sampled_from(["1e400", "nan", "inf", "-inf", "", '"', '""x', "1,5",
                                         "0x10", "1_000", "٣", "1e-400"]),
                        st.floats(allow_nan=True, allow_infinity=True).map(repr),
                        st.text(max_size=12))


@st.composite
def mutated_csv(draw, header: list[str], rows: list[list[str]]):
    """CSV text of ``rows`` under ``header`` with broken cells, rows and lines."""
    rows = [list(r) for r in rows]
    header = list(header)
    for _ in range(draw(st.integers(1, 4))):
        kind = draw(st.integers(0, 9))
        if kind <= 5 and rows:
            i = draw(st.integers(0, len(rows) - 1))
            if rows[i]:
                rows[i][draw(st.integers(0, len(rows[i]) - 1))] = draw(cell_values)
        elif kind == 6 and rows:
            i = draw(st.integers(0, len(rows) - 1))
            rows[i] = rows[i][:draw(st.integers(0, len(rows[i])))]
        elif kind == 7:
            header[draw(st.integers(0, len(header) - 1))] = draw(st.sampled_from(TEXTS))
        elif kind == 8:
            rows = rows[:draw(st.integers(0, len(rows)))]
        else:
            rows.insert(draw(st.integers(0, len(rows))), [draw(cell_values) for _ in header] * 2)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows(rows)
    text = buf.getvalue()
    if draw(st.integers(0, 15)) == 0:
        text = draw(st.sampled_from(["", "\n\n", "\ufeff" + text, text + "\x00", text[: len(text) // 2],
                                     "a,b\n" + "\"" * 3 + "\n"]))
    return text


# --- checks ---------------------------------------------------------------------------------
def _expect_exit(rc: int, err: str, path: Path | None, allowed=(0, 2)) -> None:
    assert rc in allowed, f"exit {rc}: {err[-500:]}"
    if rc == 2:
        assert one_line_error(err), f"not one line: {err!r}"
        if path is not None and "--" not in err.split(":")[1]:
            assert str(path) in err, f"the message does not name the file: {err!r}"


def _safe_csv_cells(path: Path) -> list[dict]:
    with path.open(encoding="utf-8", newline="") as fh:
        rows = list(csv.DictReader(fh))
    for r in rows:
        for v in r.values():
            if v and v[0] in "=+-@\t\r":
                float(v)  # only a plain number may start like a formula
    return rows


def check_result_json(doc) -> None:
    """``uwbc export`` on a generated result: exit 0 with the doc's anchors, or 2."""
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "result.json"
        src.write_text(dumps(doc), encoding="utf-8")
        out = Path(tmp) / "anchors.csv"
        rc, _, err = call_uwbc("export", src, "--format", "csv", "-o", out)
        _expect_exit(rc, err, src)
        if rc == 0:
            rows = _safe_csv_cells(out)
            doc = json.loads(src.read_text(encoding="utf-8"))  # the document as written
            anchors = [d for d in doc["devices"] if d["role"] == "anchor"]
            assert [r["id"] for r in rows] == [d["id"] for d in anchors]
            for r, d in zip(rows, anchors):
                assert all(is_valid_id(r["id"]) for r in rows)
                for k, axis in enumerate("xyz"):
                    assert abs(float(r[axis]) - float(d["position"][k])) <= 5e-5 + 1e-9 * abs(
                        float(d["position"][k]))
                    s = float(r[f"sigma_{axis}"])
                    assert math.isfinite(s) and s >= 0
        else:
            assert not out.exists()


def check_heatmap(doc) -> None:
    """``uwbc heatmap`` (CSV, coarse grid) on a generated result: exit 0 or 2."""
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "result.json"
        src.write_text(dumps(doc), encoding="utf-8")
        out = Path(tmp) / "map.csv"
        rc, _, err = call_uwbc("heatmap", src, "-o", out, "--step", "2")
        _expect_exit(rc, err, src)
        if rc == 0:
            for r in _safe_csv_cells(out):
                if r["sigma3_m"]:
                    v = float(r["sigma3_m"])
                    assert math.isfinite(v) and v >= 0


def check_site(doc) -> None:
    """The site reader (every command that takes a site calls it first)."""
    from app.core.site.layout import load_site

    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "site.json"
        src.write_text(dumps(doc), encoding="utf-8")
        try:
            site = load_site(src)
        except InputError as exc:
            assert one_line_error(str(exc)) and str(src) in str(exc), str(exc)
            return
        for d in site.devices:
            assert is_valid_id(d.id, 16)
            assert all(math.isfinite(v) and abs(v) <= 1e5 for v in d.position_m)
            assert math.isfinite(d.clock_ppm) and math.isfinite(d.hw_delay_ns)
        assert isinstance(site.seed, int) and len(site.name) <= 100


def check_csv_pairs(text: str) -> None:
    """``uwbc hw-delay`` on generated pairs: exit 0 (delays and registers in range), 1, or 2."""
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "pairs.csv"
        src.write_text(text, encoding="utf-8")
        out = Path(tmp) / "delays.csv"
        rc, _, err = call_uwbc("hw-delay", src, "-o", out, "--partial")
        _expect_exit(rc, err, src)
        if rc == 0:
            for r in _safe_csv_cells(out):
                assert is_valid_id(r["device"])
                if r["antenna_delay_ticks"]:
                    assert 0 <= int(r["antenna_delay_ticks"]) <= 0xFFFF
                if r["delay_ns"]:
                    assert abs(float(r["delay_ns"])) <= 70  # |measured - true| <= 10 m


def check_csv_ranges(text: str) -> None:
    """The ranges reader of ``uwbc solve``: a checked RangeData or one InputError."""
    from app.core.topology.data import parse_ranges

    try:
        data = parse_ranges(text, source="ranges.csv")
    except InputError as exc:
        assert one_line_error(str(exc)) and "ranges.csv" in str(exc), str(exc)
        return
    assert all(is_valid_id(d) for d in data.device_ids)
    assert ((data.range_m > 0) & (data.range_m <= 1e5)).all()


def check_csv_rss(text: str) -> None:
    """``uwbc rss-fit`` on generated samples: exit 0 (finite coefficients), 1 or 2."""
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "samples.csv"
        src.write_text(text, encoding="utf-8")
        out = Path(tmp) / "coeffs.json"
        rc, _, err = call_uwbc("rss-fit", src, "-o", out)
        _expect_exit(rc, err, src, allowed=(0, 1, 2))
        if rc == 0:
            doc = json.loads(out.read_text())
            assert all(math.isfinite(doc[k]) for k in ("a1", "a2", "a3"))


def check_survey(text: str) -> None:
    """The survey check every command uses (app.workflow.survey.check_file)."""
    from app.workflow.survey import check_file

    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "survey.csv"
        src.write_text(text, encoding="utf-8")
        try:
            check = check_file(src, [f"A{k}" for k in range(1, 9)])
        except InputError as exc:
            assert one_line_error(str(exc)) and str(src) in str(exc), str(exc)
            return
        for p in check.problems:
            assert one_line_error(p.text())
        if check.survey is not None:
            assert all(is_valid_id(d) for d in check.survey.ids)


def check_fleet_export(doc) -> None:
    """``uwbc devices --import`` of a generated export into a new database: exit 0 or 2."""
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "fleet.json"
        src.write_text(dumps(doc), encoding="utf-8")
        db = Path(tmp) / "cal.db"
        rc, _, err = call_uwbc("devices", "--import", src, "--db", db)
        _expect_exit(rc, err, src)
        if rc == 0:
            rc2, out, err2 = call_uwbc("devices", "--csv", "--db", db)
            assert rc2 == 0, err2
            for r in csv.DictReader(out.splitlines()):
                assert not r["id"] or is_valid_id(r["id"]) or len(r["id"]) == 4


def check_ports_file(text: str) -> None:
    """The ports-file reader of ``uwbc record``: candidates with checked ids, or one error."""
    from app.link.discovery import read_ports_file

    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "ports.txt"
        src.write_text(text, encoding="utf-8", errors="surrogateescape")
        try:
            cands = read_ports_file(src)
        except InputError as exc:
            assert one_line_error(str(exc)) and str(src) in str(exc), str(exc)
            return
        for c in cands:
            assert is_valid_id(c.device_id) and c.path and "\n" not in c.path


def check_wire(data: bytes) -> None:
    """The frame decoder and message decoders: messages or ProtocolError, nothing else."""
    from app.link.framing import FrameDecoder
    from app.link.protocol import decode_message

    dec = FrameDecoder()
    for msg_type, payload in dec.feed(data):
        try:
            msg = decode_message(msg_type, payload)
        except ProtocolError as exc:
            assert one_line_error(str(exc))
            continue
        again = decode_message(msg_type, msg.payload())
        assert type(again) is type(msg)
        label = getattr(msg, "label", "")
        assert not label or is_valid_id(label, 16)
    assert dec.pending <= 4096


# --- strategies per format ------------------------------------------------------------------
def _site_base():
    return json.loads(DEMO_SITE.read_text())


def _fleet_base():
    return {"format": "uwbc-calibrations", "format_version": 1, "exported_at": "2026-01-01T00:00:00Z",
            "source": "x.db", "devices": [{
                "eui64": "70B3D5B1E0000001", "short_id": "A1", "role": "anchor", "label": "A1",
                "board": "DWM1001-DEV", "antenna": "chip", "firmware": "aura-1.4.2",
                "uwb_config": "ch5-prf64-p128-6800kbps", "first_seen": "2026-01-01T00:00:00Z",
                "last_seen": "2026-01-01T00:00:00Z",
                "hw_delay": [{"uid": "u1", "uwb_config": "ch5-prf64-p128-6800kbps", "delay_ns": 0.4,
                              "std_ns": 0.02, "measured_at": "2026-01-01T00:00:00Z",
                              "current": True}],
                "bias": [], "clock": []}]}


def _wire_frames():
    from app.link.framing import encode_frame
    from app.link.wire import _REGISTRY

    types = sorted(_REGISTRY)
    frame = st.builds(lambda t, p: encode_frame(t, p), st.sampled_from(types + [0, 0xFF]),
                      st.binary(max_size=80))
    return st.lists(st.one_of(frame, st.binary(max_size=40), st.just(b"\xc0" * 3),
                              st.just(b"\xdb\xdc\xdb")), max_size=6).map(b"".join)


RANGES_HEADER = ["from", "to", "range_m", "std_m", "rssi_dbm"]
RANGES_ROWS = [["A1", "A2", "5.01", "0.05", "-80"], ["A1", "A3", "7.2", "", ""],
               ["A2", "A3", "4.4", "0.04", "-82"], ["A1", "T1", "3.3", "", "-79"]]
RSS_ROWS = [[f"{-70 - k * 2}", f"{3 + 0.02 * k:.3f}", "3"] for k in range(12)]
SURVEY_ROWS = [["A1", "0.3", "0.4", "2.6", ""], ["A2", "19.6", "0.5", "2.9", "0.01"],
               ["A3", "19.5", "14.6", "2.5", ""], ["A4", "0.4", "14.5", "3.2", ""]]
PORTS_LINES = st.lists(st.one_of(
    st.builds(lambda i, p: f"{i} {p}", st.sampled_from(TEXTS), st.sampled_from(TEXTS + ("/dev/ttyACM0",))),
    st.just("# comment"), st.just(""), st.text(max_size=30)), max_size=6).map("\n".join)

FORMATS = {
    "result_json": (mutated_json(fresh_result), check_result_json),
    "heatmap_result": (mutated_json(fresh_result, 2), check_heatmap),
    "site_json": (mutated_json(_site_base), check_site),
    "fleet_export": (mutated_json(_fleet_base), check_fleet_export),
    "csv_pairs": (mutated_csv(["a", "b", "measured_m", "true_m"], pairs_rows(rows_per_pair=3)),
                  check_csv_pairs),
    "csv_ranges": (mutated_csv(RANGES_HEADER, RANGES_ROWS), check_csv_ranges),
    "csv_rss_samples": (mutated_csv(["rssi_dbm", "measured_m", "true_m"], RSS_ROWS), check_csv_rss),
    "survey": (mutated_csv(["id", "x", "y", "z", "std_m"], SURVEY_ROWS), check_survey),
    "ports_file": (PORTS_LINES, check_ports_file),
    "wire": (None, check_wire),  # built lazily: needs the protocol registry
}


def strategy(name: str):
    """The hypothesis strategy of one format."""
    strat, _ = FORMATS[name]
    return _wire_frames() if name == "wire" else strat


def copy_doc(doc):
    return copy.deepcopy(doc)
