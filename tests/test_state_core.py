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

from service.filters.ekf import EKF, AugmentedEKF
from service.filters.meta import MetaFilterEngine
from service.state.record import SCHEMA_VERSION, RecordError, SessionRecord, decode, encode
from service.state.sqlite import SQLiteStore
from service.state.store import StateFileError
from training.export import export_untrained

CORE = ("service.sessions", "service.batching", "service.backends", "service.filters.ekf",
        "service.filters.meta", "service.state.snapshotter", "service.state.sqlite",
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
                           (str(SCHEMA_VERSION + 1),))
            expect = f"schema {SCHEMA_VERSION + 1}, newer than this service reads"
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
