"""The session journal: exact round trip, atomic batches, readers never blocked by the writer."""

import math
import sqlite3
import threading

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from app.core.ranging.exchange import EXCHANGE_FIELD_NAMES, EXCHANGE_FIELDS
from app.errors import InputError, StoreError
from app.store import CalibrationStore


@pytest.fixture
def store(tmp_path):
    s = CalibrationStore(tmp_path / "cal.db")
    yield s
    s.close()


def full_row(i):
    """A complete exchange as the recorder would give it (40-bit ticks near the wrap)."""
    base = (1 << 40) - 5000 + i
    return {"initiator": "A1", "responder": f"A{2 + i % 3}", "time_s": 0.01 * i,
            "range_m": 4.2 + 1e-3 * i, "rssi_dbm": -80.5, "fp_dbm": -82.25,
            "poll_tx": base, "poll_rx": base + 7, "resp_tx": base + 11, "resp_rx": base + 13,
            "final_tx": base + 17, "final_rx": base + 19, "cir_power": 1234, "fp_amp1": 5000,
            "fp_amp2": 6000, "fp_amp3": 7000, "rx_pacc": 120, "std_noise": 40,
            "temperature_c": 24.5, "reporter": "A1", "seq": i}


def test_rows_come_back_exactly_in_journal_order(store):
    sid = store.begin_session(kind="record", meta={"ports": ["/dev/pts/4"], "seconds": 5})
    rows = [full_row(i) for i in range(250)]
    with store.journal(sid) as writer:
        assert writer.append(rows[:100]) == 100
        assert writer.append(rows[100:]) == 150
    assert store.session_exchanges(sid) == rows
    assert list(store.iter_session_exchanges(sid, batch=7)) == rows
    assert store.session(sid).meta == {"ports": ["/dev/pts/4"], "seconds": 5}


def test_missing_keys_are_null_and_unknown_keys_survive_in_extra(store):
    sid = store.begin_session()
    row = {"initiator": "T1", "responder": "A3", "range_m": 2.5, "quality": 87,
           "cir": [1, 2, 3], "note": {"nlos": True}}
    with store.journal(sid) as writer:
        writer.append([row])
    (back,) = store.session_exchanges(sid)
    assert {k: back[k] for k in row} == row
    assert all(back[k] is None for k in EXCHANGE_FIELD_NAMES if k not in row)
    raw = store._conn().execute("SELECT poll_tx, extra FROM exchanges").fetchone()
    assert raw[0] is None and '"quality":87' in raw[1]


def test_values_that_do_not_fit_their_column_are_kept_not_dropped(store):
    """Garbage from a serial line must neither abort the batch nor vanish."""
    sid = store.begin_session()
    rows = [{"initiator": "A1", "poll_tx": "12x", "range_m": "n/a", "seq": 1},
            {"initiator": "A1", "poll_tx": "4096", "range_m": "3.25", "seq": 2.0}]
    with store.journal(sid) as writer:
        assert writer.append(rows) == 2
    first, second = store.session_exchanges(sid)
    assert first["poll_tx"] == "12x" and first["range_m"] == "n/a"
    assert second["poll_tx"] == 4096 and second["range_m"] == 3.25 and second["seq"] == 2
    cols = store._conn().execute("SELECT poll_tx, range_m FROM exchanges ORDER BY id").fetchall()
    assert cols == [(None, None), (4096, 3.25)]


def test_numpy_values_are_stored_as_plain_numbers(store):
    np = pytest.importorskip("numpy")
    sid = store.begin_session()
    with store.journal(sid) as writer:
        writer.append([{"poll_tx": np.int64(1 << 39), "range_m": np.float32(1.5),
                        "rssi_dbm": np.float64(-79.0), "extra_arr": np.arange(3)}])
    (back,) = store.session_exchanges(sid)
    assert back["poll_tx"] == 1 << 39 and type(back["poll_tx"]) is int
    assert back["range_m"] == 1.5 and back["rssi_dbm"] == -79.0
    assert back["extra_arr"] == [0, 1, 2]


def test_a_batch_is_one_transaction_all_or_nothing(store):
    sid = store.begin_session()
    with store.journal(sid) as writer:
        writer.append([full_row(0)])
        with pytest.raises(InputError, match="journal row 2"):
            writer.append([full_row(1), full_row(2), "not a dict"])
    assert [r["seq"] for r in store.session_exchanges(sid)] == [0]


def test_journal_of_unknown_session_is_refused(store):
    with pytest.raises(InputError, match="session 99 does not exist"):
        store.journal(99)


def test_closed_writer_refuses_to_write(store):
    sid = store.begin_session()
    writer = store.journal(sid)
    writer.close()
    writer.close()
    with pytest.raises(StoreError, match="closed"):
        writer.append([full_row(0)])


def test_events_round_trip_with_extra_keys_in_the_payload(store):
    sid = store.begin_session()
    events = [{"kind": "link_lost", "reporter": "A2", "seq": 17, "time_s": 3.5,
               "payload": {"port": "/dev/ttyACM1"}, "reason": "unplugged"},
              {"kind": "status", "reporter": "A1", "seq": 18, "time_s": 3.6}]
    with store.journal(sid) as writer:
        assert writer.append_events(events) == 2
        with pytest.raises(InputError, match="event 0: has no kind"):
            writer.append_events([{"reporter": "A1"}])
    assert store.session_events(sid) == [
        {"kind": "link_lost", "reporter": "A2", "seq": 17, "time_s": 3.5,
         "payload": {"port": "/dev/ttyACM1", "reason": "unplugged"}},
        {"kind": "status", "reporter": "A1", "seq": 18, "time_s": 3.6, "payload": {}}]


def test_end_session_records_counts_and_merges_meta(store):
    sid = store.begin_session(kind="record", site="Hall 3", meta={"ports": ["p1"]})
    store.end_session(sid, received=120, lost=3, meta={"stopped": "timer"})
    s = store.session(sid)
    assert (s.kind, s.site, s.received, s.lost) == ("record", "Hall 3", 120, 3)
    assert s.meta == {"ports": ["p1"], "stopped": "timer"}
    assert s.ended_at >= s.started_at
    with pytest.raises(InputError):
        store.end_session(sid + 1)


def test_pair_window_and_count_queries_match_a_plain_filter(store):
    sid = store.begin_session()
    rows = [full_row(i) for i in range(300)]
    with store.journal(sid) as writer:
        writer.append(rows)
    pair = store.exchanges_between(sid, "A3", "A1")
    assert pair == [r for r in rows if {r["initiator"], r["responder"]} == {"A1", "A3"}]
    window = store.exchanges_in_window(sid, 1.0, 1.5)
    assert window == [r for r in rows if 1.0 <= r["time_s"] < 1.5]
    assert store.exchange_counts(sid) == {"A1": 300}


def test_reader_is_not_blocked_by_an_open_write_transaction(tmp_path):
    """A GUI read during a long write: WAL lets it read the last commit without waiting."""
    path = tmp_path / "cal.db"
    writer_store = CalibrationStore(path)
    sid = writer_store.begin_session()
    with writer_store.journal(sid) as writer:
        writer.append([full_row(0)])
    blocker = sqlite3.connect(path, isolation_level=None)
    blocker.execute("BEGIN IMMEDIATE")  # holds the write lock like a writer mid-batch
    blocker.execute("INSERT INTO exchanges (session_id, seq) VALUES (?, 999)", (sid,))
    # busy timeout 0: any wait for a lock would raise at once instead of blocking
    reader = CalibrationStore(path, busy_timeout_s=0)
    try:
        assert [r["seq"] for r in reader.session_exchanges(sid)] == [0]
        assert reader.devices() == []
    finally:
        blocker.execute("ROLLBACK")
        blocker.close()
        reader.close()
        writer_store.close()


def test_reader_thread_sees_whole_batches_while_a_writer_appends(tmp_path):
    path = tmp_path / "cal.db"
    store = CalibrationStore(path)
    sid = store.begin_session()
    batch, n_batches = 50, 60
    seen: list[int] = []
    done = threading.Event()
    failure: list[BaseException] = []

    def record():
        try:
            with store.journal(sid) as writer:
                for b in range(n_batches):
                    writer.append([full_row(b * batch + i) for i in range(batch)])
        except BaseException as exc:  # reported to the main thread
            failure.append(exc)
        finally:
            done.set()

    t = threading.Thread(target=record)
    t.start()
    while not done.is_set():
        seen.append(sum(store.exchange_counts(sid).values()))
    t.join(timeout=120)
    assert not failure
    seen.append(sum(store.exchange_counts(sid).values()))
    assert all(n % batch == 0 for n in seen), "a reader saw half a batch"
    assert seen == sorted(seen) and seen[-1] == batch * n_batches
    store.close()


def test_one_store_used_from_several_threads_keeps_every_write(tmp_path):
    store = CalibrationStore(tmp_path / "cal.db")
    errors: list[BaseException] = []

    def add(k):
        try:
            for i in range(20):
                store.upsert_device(f"{k:08X}{i:08X}", short_id=f"D{k}-{i}", role="anchor")
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=add, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert not errors
    assert len(store.devices()) == 80
    store.close()


_field_values = {
    int: st.integers(min_value=-(1 << 63), max_value=(1 << 63) - 1) | st.none(),
    float: st.floats(allow_nan=False, width=64) | st.none(),
    str: st.text(max_size=8) | st.none(),
}
exchange_rows = st.fixed_dictionaries(
    {}, optional={name: _field_values[kind] for name, kind, _ in EXCHANGE_FIELDS}
    | {"x_note": st.text(max_size=5), "x_num": st.integers(-10, 10)})


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(rows=st.lists(exchange_rows, min_size=1, max_size=20))
def test_any_rows_round_trip_exactly(tmp_path, rows):
    with CalibrationStore(tmp_path / "prop.db") as store:
        sid = store.begin_session()
        with store.journal(sid) as writer:
            assert writer.append(rows) == len(rows)
        back = store.session_exchanges(sid)
    assert len(back) == len(rows)
    for sent, got in zip(rows, back):
        for key, value in sent.items():
            if isinstance(value, float) and math.isinf(value):
                assert got[key] == value
            else:
                assert got[key] == value and type(got[key]) is type(value), key


def test_connections_of_finished_threads_are_closed(tmp_path):
    """A GUI starts many short workers; their connections must not pile up."""
    store = CalibrationStore(tmp_path / "cal.db")
    seen = []
    for k in range(10):
        t = threading.Thread(target=lambda: seen.append(len(store.devices())))
        t.start()
        t.join(timeout=60)
    store.devices()  # a new connection for this thread prunes the finished ones
    assert seen == [0] * 10
    assert len(store._all) <= 2
    store.close()
