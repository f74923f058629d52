"""Session state as plain data: the core's imports, filter snapshots that continue exactly,
the records' encoding, and the SQLite store's refusals (each with its message)."""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys

import numpy as np
import pytest
from conftest import ROOT, experiments

from filters.ekf import EKF, AugmentedEKF
from filters.meta import MetaFilterEngine
from service.core.record import RecordError, SessionRecord, decode, encode
from service.state.sqlite import LAYOUT_VERSION, SQLiteStore
from service.state.store import StateFileError
from training.export import export_untrained

CORE = ("service.core.sessions", "service.core.batching", "service.core.backends", "filters.ekf",
        "filters.meta", "service.state.snapshotter", "service.state.sqlite",
        "service.lifecycle")


def test_the_core_imports_no_web_or_zenoh_layer():
    code = (f"import sys\nfor m in {CORE!r}: __import__(m)\n"
            "print(sorted({m.split('.')[0] for m in sys.modules} & "
            "{'fastapi', 'starlette', 'zenoh', 'uvicorn'}))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "[]", out.stdout


@pytest.fixture(scope="module")
def data():
    return experiments(4, 300, seed=21)


@pytest.mark.parametrize("cls", [EKF, AugmentedEKF])
@pytest.mark.parametrize("cut", [0, 1, 137])
def test_ekf_state_continues_bit_for_bit(cls, cut, data):
    u, y, p = data["u"][0], data["y"][0], data["params"][0]
    whole = cls(p)
    ref = [whole.step(u[k], y[k]) for k in range(len(u))]
    first = cls(p)
    for k in range(cut):
        first.step(u[k], y[k])
    # through the record's encoding, as the store keeps it
    state = _roundtrip_filter(first.state())
    second = cls(p)
    second.set_state(state)
    for k in range(cut, len(u)):
        e = second.step(u[k], y[k])
        assert e.k == ref[k].k
        assert e.x_hat.tobytes() == ref[k].x_hat.tobytes()
        assert e.x_std.tobytes() == ref[k].x_std.tobytes()


def test_ekf_refuses_a_state_of_another_shape(data):
    f = AugmentedEKF()
    before = f.state()
    with pytest.raises(ValueError, match="does not fit"):
        f.set_state(EKF().state())
    assert json.dumps({k: np.asarray(v).tolist() for k, v in f.state().items()}) == \
        json.dumps({k: np.asarray(v).tolist() for k, v in before.items()})


@pytest.fixture(scope="module", params=[16, 0], ids=["anchor16", "anchor0"])
def tiny(request, tmp_path_factory):
    return export_untrained(tmp_path_factory.mktemp("m") / "tiny.pt", preset="tiny", seed=3,
                            anchor=request.param)


@pytest.mark.parametrize("cut", [1, 40, 64, 65, 100, 171])
def test_meta_state_continues_as_the_stream_would(tiny, cut, data):
    """A stream moved at ``cut`` (before, at and after window rebuilds) into a fresh engine
    through its plain state gives the estimates of the stream that never moved (1e-5)."""
    w = np.concatenate([data["u"][1], data["y"][1]], axis=1)
    engine = MetaFilterEngine(tiny)
    s = engine.open()
    ref = [engine.step_many([s], w[k:k + 1, :2], w[k:k + 1, 2:])[0] for k in range(len(w))]
    a = engine.open()
    for k in range(cut):
        engine.step_many([a], w[k:k + 1, :2], w[k:k + 1, 2:])
    state = _roundtrip_filter(engine.state_of(a))
    other = MetaFilterEngine(tiny)
    b = other.open()
    other.restore_states([b], [state])
    for k in range(cut, len(w)):
        e = other.step_many([b], w[k:k + 1, :2], w[k:k + 1, 2:])[0]
        assert e.k == k
        np.testing.assert_allclose(e.x_hat, ref[k].x_hat, rtol=1e-5, atol=0)
        np.testing.assert_allclose(e.x_std, ref[k].x_std, rtol=1e-5, atol=0)


def test_meta_refuses_an_inconsistent_state(tiny, data):
    engine = MetaFilterEngine(tiny)
    s = engine.open()
    for k in range(70):
        engine.step_many([s], data["u"][0][k:k + 1], data["y"][0][k:k + 1])
    state = engine.state_of(s)
    fresh = engine.open()
    with pytest.raises(ValueError, match="inconsistent"):
        engine.restore_states([fresh], [{**state, "pos": state["pos"] + 1}])
    with pytest.raises(ValueError, match="window scheme"):
        engine.restore_states([fresh], [{**state, "n_ctx": 500}])
    assert fresh.n_seen == 0


def _record(sid="s1", **kw) -> SessionRecord:
    rng = np.random.default_rng(5)
    base = dict(session_id=sid, backend="ekf", k=41, params=rng.random(19), created_at=1.5,
                last_seen_at=2.5, n_outside_support=0,
                last={"k": 41, "x_hat": rng.random(2), "x_std": rng.random(2),
                      "in_support": None},
                ring=rng.random((42, 8)), filter=EKF().state(), snapshot_at=3.5)
    return SessionRecord(**{**base, **kw})


def _roundtrip_filter(state: dict) -> dict:
    header, blob = encode(_record(filter=state))
    return decode("s1", None, "ekf", 41, 3.5, None, header, blob).filter


def test_a_record_comes_back_bit_for_bit():
    rec = _record()
    header, blob = encode(rec)
    back = decode(rec.session_id, None, rec.backend, rec.k, rec.snapshot_at, None, header, blob)
    assert back.params.tobytes() == rec.params.tobytes()
    assert back.ring.tobytes() == rec.ring.tobytes()
    assert back.last["x_hat"].tobytes() == rec.last["x_hat"].tobytes()
    for key in ("x", "P", "post"):
        assert back.filter[key].tobytes() == rec.filter[key].tobytes()  # NaN included
    assert back.filter["k"] == rec.filter["k"]


def test_a_truncated_record_is_refused():
    header, blob = encode(_record())
    with pytest.raises(RecordError, match="truncated"):
        decode("s1", None, "ekf", 41, 3.5, None, header, blob[:-9])


# --- the SQLite store ----------------------------------------------------------------------
def test_the_store_keeps_records_and_the_clean_flag(tmp_path):
    path = tmp_path / "st.sqlite"
    store = SQLiteStore(path)
    assert store.open().records == []
    store.write([_record("a"), _record("b")], [])
    store.write([_record("b", k=50)], ["a"], clean=True)
    store.close()
    with sqlite3.connect(path) as db:
        assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    again = SQLiteStore(path)
    opened = again.open()
    assert opened.clean and [(r.session_id, r.k) for r in opened.records] == [("b", 50)]
    again.close()
    assert not SQLiteStore(path).open().clean  # opened (in use) and not closed cleanly


def test_a_second_service_on_the_same_file_is_refused_until_the_first_closes(tmp_path):
    path = tmp_path / "st.sqlite"
    first = SQLiteStore(path)
    first.open()
    first.write([_record("a")], [])
    with pytest.raises(StateFileError, match="in use by another running service") as err:
        SQLiteStore(path).open()
    assert str(path.resolve()) in str(err.value) and "EVAP_STATE" in str(err.value)
    first.close()
    second = SQLiteStore(path)
    assert [r.session_id for r in second.open().records] == ["a"]  # nothing lost by refusing
    second.close()


def _valid_file(path):
    store = SQLiteStore(path)
    store.open()
    store.write([_record(f"s{i}", ring=np.zeros((500, 8))) for i in range(20)], [], clean=True)
    store.close()


@pytest.mark.parametrize("damage", ["garbage", "truncated", "newer_schema", "bad_record"])
def test_an_unreadable_file_stops_the_start_with_a_message(tmp_path, damage):
    path = tmp_path / "st.sqlite"
    if damage == "garbage":
        path.write_bytes(np.random.default_rng(1).bytes(10000))
        expect = "not a readable SQLite database"
    else:
        _valid_file(path)
        if damage == "truncated":
            raw = path.read_bytes()
            path.write_bytes(raw[:len(raw) // 2])
            expect = "damaged|cannot be read|malformed"
        elif damage == "newer_schema":
            with sqlite3.connect(path) as db:
                db.execute("UPDATE meta SET value = ? WHERE key = 'schema'",
                           (str(LAYOUT_VERSION + 1),))
            expect = f"schema {LAYOUT_VERSION + 1}, newer than this service reads"
        else:
            with sqlite3.connect(path) as db:
                db.execute("UPDATE sessions SET data = substr(data, 1, 100) WHERE id = 's3'")
            expect = "'s3'.*truncated"
    before = path.read_bytes()
    with pytest.raises(StateFileError, match=expect) as err:
        SQLiteStore(path).open()
    assert str(path.resolve()) in str(err.value) and "EVAP_STATE_RESET=1" in str(err.value)
    assert path.read_bytes() == before  # untouched
    opened = SQLiteStore(path, reset=True).open()  # moved aside, started empty
    assert opened.records == [] and opened.moved_aside.read_bytes() == before


# --- the SQLite store's rows: only the new samples are written ------------------------------
class _Stream:
    """A session's samples as rows fixed per k (as the service's are: a row never changes once
    its sample is applied), and its record at any k: a ring of the last ``window`` rows and a
    meta-filter-like window of raw samples, both ending at k."""

    def __init__(self, sid: str, seed: int, window: int = 50, n: int = 400):
        rng = np.random.default_rng(seed)
        self.sid, self.window = sid, window
        self.ring_rows, self.raw = rng.normal(size=(n, 8)), rng.normal(size=(n, 3))
        self.ring_rows[rng.random(n) < 0.2, 7] = np.nan  # in_support unknown: NaN is data

    def record(self, k: int) -> SessionRecord:
        lo = max(0, k - self.window + 1)
        return _record(self.sid, backend="meta_filter", k=k, ring=self.ring_rows[lo:k + 1],
                       filter={"n_ctx": self.window, "n_seen": k + 1,
                               "prefix": self.raw[:min(k + 1, 5)],
                               "recent": self.raw[lo:k + 1]})


def _store_at(tmp_path, s: _Stream, k: int):
    """A store open on a new file that holds ``s`` at ``k``: (path, s, store)."""
    path = tmp_path / "st.sqlite"
    store = SQLiteStore(path)
    store.open()
    store.write([s.record(k)], [])
    return path, s, store


def _same(a: SessionRecord, b: SessionRecord) -> None:
    assert (a.session_id, a.k) == (b.session_id, b.k)
    assert a.ring.shape == b.ring.shape and a.ring.tobytes() == b.ring.tobytes()
    for key in ("prefix", "recent"):
        assert a.filter[key].shape == b.filter[key].shape
        assert a.filter[key].tobytes() == b.filter[key].tobytes()
    assert a.filter["n_seen"] == b.filter["n_seen"]


def test_snapshots_append_rows_and_read_back_whole_records(tmp_path):
    """Random steps (one sample, a few, more than a window, none), deletions, an id created
    again from k = 0: after every write a fresh open reads back exactly the records last
    written, and the file keeps no chunk that left its window and at most MAX_CHUNKS."""
    from service.state.sqlite import MAX_CHUNKS

    rng = np.random.default_rng(11)
    path = tmp_path / "st.sqlite"
    streams = {f"s{i}": _Stream(f"s{i}", seed=i) for i in range(4)}
    k = {sid: -1 for sid in streams}
    store = SQLiteStore(path)
    store.open()
    for step in range(60):
        for sid in streams:
            k[sid] = min(399, k[sid] + int(rng.choice([0, 1, 1, 1, 1, 3, 17, 70])))
        deleted = []
        if step in (20, 41):  # deleted, then created again: its k starts over
            deleted, k["s2"] = ["s2"], -1
        written = [streams[s].record(k[s]) for s in streams if k[s] >= 0]
        store.write(written, deleted)
        if step % 6 == 5:
            store.close()
            store = SQLiteStore(path)
            back = {r.session_id: r for r in store.open().records}
            assert sorted(back) == sorted(r.session_id for r in written)
            for r in written:
                _same(back[r.session_id], r)
            with sqlite3.connect(path) as db:
                chunks = db.execute("SELECT session_id, k_lo, k_hi FROM row_chunks").fetchall()
            for sid in k:  # a bounded file: no chunk that left its window, few chunks
                mine = [(lo, hi) for s, lo, hi in chunks if s == sid]
                assert len(mine) <= MAX_CHUNKS
                assert all(hi >= k[sid] - 50 + 1 for _, hi in mine), (sid, k[sid], mine)
    store.close()


def test_a_snapshot_writes_only_the_new_rows(tmp_path):
    """A session one sample further on adds a chunk of one row (and rewrites its small
    record); the chunk written before stays as it was."""
    path, s, store = _store_at(tmp_path, _Stream("a", seed=3), k=100)
    with sqlite3.connect(path) as db:
        before = db.execute("SELECT rowid, k_lo, k_hi, data FROM row_chunks").fetchall()
    store.write([s.record(101)], [])
    with sqlite3.connect(path) as db:
        after = db.execute("SELECT rowid, k_lo, k_hi, data FROM row_chunks").fetchall()
        record_bytes = db.execute("SELECT length(header) + length(data) FROM sessions").fetchone()
    assert [c[1:3] for c in before] == [(51, 100)]
    assert after[0] == before[0] and [c[1:3] for c in after[1:]] == [(101, 101)]
    assert len(after[1][3]) == 8 * (8 + 3)  # one ring row and one raw sample
    whole = sum(len(part) for part in encode(s.record(101)))
    assert record_bytes[0] < whole / 4, (record_bytes, whole)
    store.close()


def test_a_failed_write_leaves_the_rows_as_they_were(tmp_path):
    """A write that SQLite aborts half way (a trigger stands in for a full disk) changes
    nothing; the next one appends from what the file really holds."""
    path, s, store = _store_at(tmp_path, _Stream("a", seed=4), k=10)
    with sqlite3.connect(path) as db:
        db.execute("CREATE TRIGGER full BEFORE INSERT ON row_chunks WHEN NEW.k_hi = 20 "
                   "BEGIN SELECT RAISE(ABORT, 'disk full'); END")
    with pytest.raises(sqlite3.DatabaseError, match="disk full"):
        store.write([s.record(20)], [])
    with sqlite3.connect(path) as db:
        db.execute("DROP TRIGGER full")
    store.write([s.record(30)], [])
    store.close()
    store = SQLiteStore(path)
    (back,) = store.open().records
    _same(back, s.record(30))
    store.close()


def test_a_layout_1_file_is_read_and_upgraded(tmp_path):
    """A file of whole records (layout 1, written here with sqlite3 alone) opens with its
    records; its next snapshot moves them to rows, and the file says layout 2."""
    path = tmp_path / "st.sqlite"
    s = _Stream("a", seed=5)
    old = s.record(120)
    header, blob = encode(old)
    with sqlite3.connect(path) as db:
        db.execute("CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)")
        db.execute("CREATE TABLE sessions (id TEXT PRIMARY KEY, tenant TEXT, backend TEXT NOT "
                   "NULL, k INTEGER NOT NULL, snapshot_at REAL NOT NULL, model_digest TEXT, "
                   "header TEXT NOT NULL, data BLOB NOT NULL)")
        db.execute("INSERT INTO meta VALUES ('schema', '1'), ('clean', '1')")
        db.execute("INSERT INTO sessions VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                   ("a", None, "meta_filter", 120, 3.5, None, header, blob))
    store = SQLiteStore(path)
    opened = store.open()
    assert opened.clean
    _same(opened.records[0], old)
    store.write([s.record(121)], [])
    store.close()
    with sqlite3.connect(path) as db:
        assert db.execute("SELECT value FROM meta WHERE key = 'schema'").fetchone() == ("2",)
        assert db.execute("SELECT k_lo, k_hi FROM row_chunks").fetchall() == [(72, 121)]
    store = SQLiteStore(path)
    _same(store.open().records[0], s.record(121))
    store.close()


@pytest.mark.parametrize("damage", ["row_missing", "row_truncated"])
def test_a_record_whose_rows_are_damaged_stops_the_start(tmp_path, damage):
    path = tmp_path / "st.sqlite"
    store = SQLiteStore(path)
    store.open()
    s = _Stream("a", seed=6)
    store.write([s.record(190)], [])  # chunks 141..190, then 191..200
    store.write([s.record(200)], [], clean=True)
    store.close()
    with sqlite3.connect(path) as db:
        if damage == "row_missing":
            db.execute("DELETE FROM row_chunks WHERE k_lo = 191")
            expect = "'a': rows of its samples 151..200 are missing"
        else:
            db.execute("UPDATE row_chunks SET data = substr(data, 1, 40) WHERE k_lo = 141")
            expect = "'a': a chunk of its samples is truncated"
    before = path.read_bytes()
    with pytest.raises(StateFileError, match=expect) as err:
        SQLiteStore(path).open()
    assert "EVAP_STATE_RESET=1" in str(err.value)
    assert path.read_bytes() == before


def test_an_array_that_reaches_further_back_than_before_is_written_whole(tmp_path):
    """The store holds whatever record it is given: a window of 10 samples at k = 100 and of
    50 at k = 101 needs rows the file never had for it, so they are written again."""
    path = tmp_path / "st.sqlite"
    s = _Stream("a", seed=7)
    short = s.record(100)
    short.filter = {**short.filter, "recent": s.raw[91:101]}
    store = SQLiteStore(path)
    store.open()
    store.write([short], [])
    store.write([s.record(101)], [])
    store.close()
    store = SQLiteStore(path)
    _same(store.open().records[0], s.record(101))
    store.close()
