"""The embedded state store: one SQLite file in WAL mode, written from the state thread.

Layout (``LAYOUT_VERSION``): ``meta(key, value)`` (``schema``, ``clean``, ``closed_at``);
``sessions(id, tenant, backend, k, snapshot_at, model_digest, header, data, rows)``, one row
per session (:mod:`service.core.record`, without its rolling arrays; ``rows``: their layout);
and ``row_chunks(session_id, k_lo, k_hi, data)``: the rolling arrays (the ring, the
meta-filter's window), samples ``k_lo..k_hi`` of one session per chunk. A snapshot appends one
chunk per session, of the samples applied since its last one, and rewrites the rest of its
record: a few hundred bytes where the whole record of a meta-filter session is about 44 KB.
Chunks get rowids in write order, so a round's chunks fill the table's last pages (keyed by
session, each would dirty a page of its own). A chunk that has left its session's window is
deleted; a session with more than ``MAX_CHUNKS`` is rewritten as one. A layout-1 file (whole
records, no ``row_chunks``) is read and upgraded in place at open.

WAL with ``synchronous=NORMAL``: a committed snapshot survives the process being killed (not
necessarily a power cut), and a reader never blocks the writer. A file that is not such a
store, is damaged, or was written by a newer schema stops the start with a
:class:`StateFileError` naming it; ``reset`` (``EVAP_STATE_RESET=1``) moves such a file aside
instead (renamed, never deleted) and starts empty.

One service at a time: ``open`` takes an exclusive lock on ``PATH.lock`` (``flock``, released
when the store closes or the process dies), and a second service pointed at the same file
refuses to start. Two processes on one file would each restore the other's sessions and
overwrite each other's snapshots (two services started side by side in one working
directory, both on the default file, did exactly that).
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import sqlite3
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from service.core.record import (
    RecordError,
    Rows,
    SessionRecord,
    decode,
    encode,
    join,
    parse_layout,
    split,
)
from service.state.store import Opened, StateFileError, paced

log = logging.getLogger("evap.state")

LAYOUT_VERSION = 2  # 1: whole records in ``sessions``; 2: rolling arrays in ``row_chunks``
MAX_CHUNKS = 64  # chunks of one session before they are rewritten as one (bounds the file)

_TABLES = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS sessions (
    id TEXT PRIMARY KEY, tenant TEXT, backend TEXT NOT NULL, k INTEGER NOT NULL,
    snapshot_at REAL NOT NULL, model_digest TEXT, header TEXT NOT NULL, data BLOB NOT NULL,
    rows TEXT);
CREATE TABLE IF NOT EXISTS row_chunks (
    session_id TEXT NOT NULL, k_lo INTEGER NOT NULL, k_hi INTEGER NOT NULL, data BLOB NOT NULL);
"""
_UPSERT = ("INSERT INTO sessions VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?) ON CONFLICT(id) DO UPDATE "
           "SET tenant = excluded.tenant, backend = excluded.backend, k = excluded.k, "
           "snapshot_at = excluded.snapshot_at, model_digest = excluded.model_digest, "
           "header = excluded.header, data = excluded.data, rows = excluded.rows")


@dataclass(slots=True)
class _Stored:
    """What the file holds of one session's rolling arrays: its chunks ``(rowid, k_lo,
    k_hi)``, oldest first, up to sample ``newest``; per array, the oldest sample whose row
    holds it (a later snapshot may append to an array only if it needs no older row)."""

    chunks: list[tuple[int, int, int]]
    newest: int
    first: dict[str, int]
_RESET = "set EVAP_STATE_RESET=1 to move it aside (renamed, not deleted) and start without " \
         "its sessions"


class _UnreadableError(Exception):
    """The file's content is the problem (what a reset may move aside)."""


class SQLiteStore:
    def __init__(self, path: Path, reset: bool = False):
        self.path = Path(path)
        self.reset = reset
        self.description = f"sqlite:///{self.path}"
        self._db: sqlite3.Connection | None = None
        self._lock: int | None = None  # the lock file's descriptor while the store is open
        self._stored: dict[str, _Stored] = {}  # session id -> its rows in the file
        self._next_rowid = 1

    # --- opening -----------------------------------------------------------------------
    def open(self) -> Opened:
        self._take_lock()
        try:
            return self._open_or_reset()
        except BaseException:
            self._release_lock()
            raise

    def _take_lock(self) -> None:
        lock_path = Path(str(self.path) + ".lock")
        try:
            fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o600)
        except OSError as exc:
            raise self._environment(exc) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise StateFileError(
                f"state file {self.path.resolve()} is in use by another running service (it "
                f"holds {lock_path.resolve()}): give each service its own EVAP_STATE, or stop "
                "the other one first") from None
        self._lock = fd

    def _release_lock(self) -> None:
        if self._lock is not None:
            os.close(self._lock)  # closing the descriptor releases the flock
            self._lock = None

    def _open_or_reset(self) -> Opened:
        try:
            return self._open()
        except _UnreadableError as exc:
            if not self.reset:
                raise StateFileError(f"state file {self.path.resolve()}: {exc}. The service "
                                     f"did not start, and the file is untouched: {_RESET}, "
                                     "or point EVAP_STATE elsewhere") from None
            aside = self._move_aside()
            log.warning("state file %s: %s; EVAP_STATE_RESET=1: moved to %s, starting without "
                        "its sessions", self.path, exc, aside)
            opened = self._open()
            opened.moved_aside = aside
            return opened

    def _open(self) -> Opened:
        where = self.path.resolve().parent
        if not where.is_dir():
            raise StateFileError(f"state file {self.path}: the directory {where} does not "
                                 "exist; create it or point EVAP_STATE elsewhere")
        try:
            db = sqlite3.connect(self.path, isolation_level=None, timeout=10.0,
                                 check_same_thread=True)
        except sqlite3.Error as exc:
            raise self._environment(exc) from None
        try:
            try:
                check = db.execute("PRAGMA quick_check").fetchall()
            except sqlite3.DatabaseError as exc:
                raise _UnreadableError(f"not a readable SQLite database ({exc})") from None
            if check != [("ok",)]:
                raise _UnreadableError(f"the database is damaged ({check[0][0]})")
            names = {r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type='table'")}
            if names and not {"meta", "sessions"} <= names:
                raise _UnreadableError(f"a SQLite database, but not a state file of this service "
                                  f"(tables {sorted(names)})")
            try:
                db.execute("PRAGMA journal_mode=WAL").fetchall()
                db.execute("PRAGMA synchronous=NORMAL")
                meta = dict(db.execute("SELECT key, value FROM meta").fetchall()) \
                    if names else {}
            except sqlite3.DatabaseError as exc:
                if isinstance(exc, sqlite3.OperationalError):
                    raise self._environment(exc) from None
                raise _UnreadableError(f"cannot be read ({exc})") from None
            try:
                schema = int(meta.get("schema", LAYOUT_VERSION))
            except ValueError:
                raise _UnreadableError(f"its schema {meta['schema']!r} is not a number") from None
            if schema > LAYOUT_VERSION:
                raise _UnreadableError(f"written with state schema {schema}, newer than this "
                                  f"service reads ({LAYOUT_VERSION}): run the newer service, "
                                  "or")
            try:  # read before anything is written: an unreadable file stays untouched
                records = self._read(db, names)
            except (sqlite3.DatabaseError, RecordError) as exc:
                raise _UnreadableError(f"a session record cannot be read back ({exc})") from None
            try:
                self._create_or_upgrade(db, schema, "schema" in meta)
            except sqlite3.DatabaseError as exc:
                if isinstance(exc, sqlite3.OperationalError):
                    raise self._environment(exc) from None
                raise _UnreadableError(f"cannot be read ({exc})") from None
            clean = meta.get("clean") == "1"
            closed_at = float(meta["closed_at"]) if "closed_at" in meta else None
            try:  # in use from now on: a crash leaves it marked unclean
                db.execute("INSERT OR REPLACE INTO meta VALUES ('clean', '0')")
            except sqlite3.OperationalError as exc:
                raise self._environment(exc) from None
        except BaseException:
            db.close()
            raise
        self._db = db
        return Opened(records, clean, closed_at)

    @staticmethod
    def _create_or_upgrade(db: sqlite3.Connection, schema: int, known: bool) -> None:
        """The tables of this layout; a layout-1 file gains the rows (its records stay whole
        until their next snapshot, which moves their rolling arrays to ``row_chunks``)."""
        db.execute("BEGIN IMMEDIATE")
        try:
            for stmt in _TABLES.split(";")[:-1]:
                db.execute(stmt)
            columns = {r[1] for r in db.execute("PRAGMA table_info(sessions)")}
            if "rows" not in columns:
                db.execute("ALTER TABLE sessions ADD COLUMN rows TEXT")
            # rows of no session (none are written without their record; a cheap check)
            db.execute("DELETE FROM row_chunks WHERE session_id NOT IN (SELECT id FROM sessions)")
            if not known or schema < LAYOUT_VERSION:
                db.execute("INSERT OR REPLACE INTO meta VALUES ('schema', ?)",
                           (str(LAYOUT_VERSION),))
            db.execute("COMMIT")
        except BaseException:
            if db.in_transaction:
                db.execute("ROLLBACK")
            raise

    def _read(self, db: sqlite3.Connection, tables: set[str]) -> list[SessionRecord]:
        """Every record, its rolling arrays joined back from ``row_chunks`` (a layout-1 file
        has neither that table nor the ``rows`` column: its records are whole)."""
        records, self._stored, self._next_rowid = [], {}, 1
        if "sessions" not in tables:
            return records
        chunks: dict[str, list[tuple[int, int, int, bytes]]] = {}
        if "row_chunks" in tables:
            for rowid, sid, lo, hi, data in db.execute(
                    "SELECT rowid, session_id, k_lo, k_hi, data FROM row_chunks ORDER BY rowid"):
                chunks.setdefault(sid, []).append((rowid, lo, hi, data))
                self._next_rowid = rowid + 1
        has_rows = "rows" in {r[1] for r in db.execute("PRAGMA table_info(sessions)")}
        for *fields, layout in db.execute(
                "SELECT id, tenant, backend, k, snapshot_at, model_digest, header, data, "
                f"{'rows' if has_rows else 'NULL'} FROM sessions ORDER BY rowid"):
            rec = decode(*fields)
            if layout is not None:  # its rolling arrays are chunks
                mine = sorted(chunks.get(rec.session_id, []), key=lambda c: c[1])
                rec, first = self._join(rec, layout, mine)
                self._stored[rec.session_id] = _Stored([c[:3] for c in mine], rec.k, first)
            records.append(rec)
        return records

    @staticmethod
    def _join(rec: SessionRecord, layout_json: str, chunks: list) -> tuple[SessionRecord, dict]:
        sid = rec.session_id
        try:
            raw = json.loads(layout_json)
        except (TypeError, ValueError):  # not JSON
            raise RecordError(f"session {sid!r}: its row layout is malformed") from None
        layout = parse_layout(sid, raw)
        width = sum(c for _, c, _ in layout)
        first = Rows(layout, [], rec.k).first_k()
        if any(len(d) != 8 * width * (hi - lo + 1) for _, lo, hi, d in chunks):
            raise RecordError(f"session {sid!r}: a chunk of its samples is truncated")
        ks = np.concatenate([np.arange(lo, hi + 1) for _, lo, hi, _ in chunks]) if chunks \
            else np.zeros(0, dtype=np.int64)
        block = np.frombuffer(b"".join(d for *_, d in chunks), dtype=np.float64)
        return join(rec, layout, ks, block.reshape(len(ks), width)), first

    def _environment(self, exc: Exception) -> StateFileError:
        where = self.path.resolve().parent
        return StateFileError(f"state file {self.path.resolve()} cannot be opened for writing "
                              f"({exc}): is {where} writable and not full? Make it so, point "
                              "EVAP_STATE at a writable place, or run with EVAP_STATE=off "
                              "(sessions then do not survive a restart)")

    def _move_aside(self) -> Path:
        stamp = time.strftime("%Y%m%dT%H%M%S")
        aside = self.path.with_name(f"{self.path.name}.unreadable-{stamp}")
        for suffix in ("", "-wal", "-shm"):
            p = Path(str(self.path) + suffix)
            if p.exists():
                p.rename(Path(str(aside) + suffix))
        return aside

    # --- writing -----------------------------------------------------------------------
    def write(self, records: list[SessionRecord], deleted: list[str],
              clean: bool = False) -> None:
        stored = dict(self._stored)  # what the file will hold once this commits
        gone: list[tuple[int]] = []  # rowids of chunks to delete
        for i in deleted:
            prev = stored.pop(i, None)
            if prev is not None:
                gone.extend((c[0],) for c in prev.chunks)
        sessions, appended, rowid = [], [], self._next_rowid
        for r in paced(records):
            base, rows = split(r)
            header, blob = encode(base)
            sessions.append((r.session_id, r.tenant, r.backend, r.k, r.snapshot_at,
                             r.model_digest, header, blob, json.dumps(rows.layout)))
            lo, first = r.k - len(rows) + 1, rows.first_k()  # lo: the oldest sample needed
            prev = stored.get(r.session_id)
            # Append only if every array's rows up to the newest stored are still valid.
            if prev is not None and prev.newest <= r.k and all(
                    f > prev.newest or f >= prev.first.get(p, r.k + 1) for p, f in first.items()):
                start = max(prev.newest + 1, lo)
                chunks = [c for c in prev.chunks if c[2] >= lo]  # still in the window
                gone.extend((c[0],) for c in prev.chunks if c[2] < lo)
                if len(chunks) >= MAX_CHUNKS:  # rewritten as one
                    gone.extend((c[0],) for c in chunks)
                    chunks, start = [], lo
            else:
                if prev is not None:
                    gone.extend((c[0],) for c in prev.chunks)
                chunks, start = [], lo
            if start <= r.k:
                appended.append((rowid, r.session_id, start, r.k, rows.block(start).tobytes()))
                chunks.append((rowid, start, r.k))
                rowid += 1
            stored[r.session_id] = _Stored(chunks, r.k, first)
        db = self._db
        db.execute("BEGIN IMMEDIATE")
        try:
            if deleted:
                db.executemany("DELETE FROM sessions WHERE id = ?", [(i,) for i in deleted])
            if gone:
                db.executemany("DELETE FROM row_chunks WHERE rowid = ?", gone)
            if sessions:
                db.executemany(_UPSERT, sessions)
            if appended:
                db.executemany("INSERT INTO row_chunks (rowid, session_id, k_lo, k_hi, data) "
                               "VALUES (?, ?, ?, ?, ?)", appended)
            db.execute("INSERT OR REPLACE INTO meta VALUES ('clean', ?)", ("1" if clean else "0",))
            if clean:
                db.execute("INSERT OR REPLACE INTO meta VALUES ('closed_at', ?)",
                           (repr(time.time()),))
            db.execute("COMMIT")
        except BaseException:
            if db.in_transaction:
                db.execute("ROLLBACK")
            raise
        self._stored, self._next_rowid = stored, rowid

    def close(self) -> None:
        if self._db is not None:
            self._db.close()
            self._db = None
        self._release_lock()
