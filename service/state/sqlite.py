"""The embedded state store: one SQLite file in WAL mode, written from the state thread.

Layout (schema ``SCHEMA_VERSION``): ``meta(key, value)`` (``schema``, ``clean``, ``closed_at``)
and ``sessions(id, tenant, backend, k, snapshot_at, model_digest, header, data)``, one row
per session (:mod:`service.state.record`). WAL with ``synchronous=NORMAL``: a committed
snapshot survives the process being killed (not necessarily a power cut), and a reader never
blocks the writer. A file that is not such a store, is damaged, or was written by a newer
schema stops the start with a :class:`StateFileError` naming it; ``reset`` (``EVAP_STATE_RESET=1``)
moves such a file aside instead (renamed, never deleted) and starts empty.

One service at a time: ``open`` takes an exclusive lock on ``PATH.lock`` (``flock``, released
when the store closes or the process dies), and a second service pointed at the same file
refuses to start. Two processes on one file would each restore the other's sessions and
overwrite each other's snapshots (two services started side by side in one working
directory, both on the default file, did exactly that).
"""

from __future__ import annotations

import fcntl
import logging
import os
import sqlite3
import time
from pathlib import Path

from service.state.record import SCHEMA_VERSION, RecordError, SessionRecord, decode, encode
from service.state.store import Opened, StateFileError

log = logging.getLogger("evap.state")

_TABLES = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS sessions (
    id TEXT PRIMARY KEY, tenant TEXT, backend TEXT NOT NULL, k INTEGER NOT NULL,
    snapshot_at REAL NOT NULL, model_digest TEXT, header TEXT NOT NULL, data BLOB NOT NULL);
"""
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
                db.executescript(_TABLES)
                meta = dict(db.execute("SELECT key, value FROM meta").fetchall())
                if "schema" not in meta:
                    db.execute("INSERT INTO meta VALUES ('schema', ?)", (str(SCHEMA_VERSION),))
            except sqlite3.DatabaseError as exc:
                if isinstance(exc, sqlite3.OperationalError):
                    raise self._environment(exc) from None
                raise _UnreadableError(f"cannot be read ({exc})") from None
            schema = int(meta.get("schema", SCHEMA_VERSION))
            if schema > SCHEMA_VERSION:
                raise _UnreadableError(f"written with state schema {schema}, newer than this "
                                  f"service reads ({SCHEMA_VERSION}): run the newer service, "
                                  "or")
            records = []
            try:
                for row in db.execute("SELECT id, tenant, backend, k, snapshot_at, model_digest, "
                                      "header, data FROM sessions ORDER BY rowid"):
                    records.append(decode(*row))
            except (sqlite3.DatabaseError, RecordError) as exc:
                raise _UnreadableError(f"a session record cannot be read back ({exc})") from None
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
        rows = []
        for r in records:
            header, blob = encode(r)
            rows.append((r.session_id, r.tenant, r.backend, r.k, r.snapshot_at,
                         r.model_digest, header, blob))
        db = self._db
        db.execute("BEGIN IMMEDIATE")
        try:
            if deleted:
                db.executemany("DELETE FROM sessions WHERE id = ?", [(i,) for i in deleted])
            if rows:
                db.executemany("INSERT OR REPLACE INTO sessions VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                               rows)
            db.execute("INSERT OR REPLACE INTO meta VALUES ('clean', ?)", ("1" if clean else "0",))
            if clean:
                db.execute("INSERT OR REPLACE INTO meta VALUES ('closed_at', ?)",
                           (repr(time.time()),))
            db.execute("COMMIT")
        except BaseException:
            if db.in_transaction:
                db.execute("ROLLBACK")
            raise

    def close(self) -> None:
        if self._db is not None:
            self._db.close()
            self._db = None
        self._release_lock()
