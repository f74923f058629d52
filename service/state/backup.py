"""``python -m service.state.backup``: an online backup of the state store, and its restore.

SQLite (``EVAP_STATE=sqlite:///PATH``): ``backup`` copies the file while the service runs,
with SQLite's backup API (a reader in WAL mode: the service's snapshots go on meanwhile), into
one self-contained file (journal mode DELETE), checked (``integrity_check``, the store's
``meta`` table) before it is renamed into place. ``restore`` writes such a backup to a state
path that does not exist yet (never over a file, never under a running service: its lock is
checked); start the service with ``EVAP_STATE`` pointing there. The sessions come back as of
the backup, as after a crash: each says so once (``restored``, with its ``k``) and its
publishers resend from ``k + 1``.

Redis (``EVAP_STATE=redis://...``): ``backup`` asks the server for a ``BGSAVE``, waits for it,
and copies the RDB file to ``--out`` when it lies on this machine (else it names it;
``redis-cli --rdb FILE`` fetches one from a remote server). A restore is Redis's own: start a
redis-server on the file (``--dir DIR --dbfilename FILE --appendonly no``), then turn
``appendonly`` back on (``CONFIG SET appendonly yes`` writes the AOF from the data).
"""

from __future__ import annotations

import argparse
import fcntl
import os
import shutil
import sqlite3
import sys
import time
from pathlib import Path

DESCRIPTION = __doc__.split("\n\n", 1)[1]


class BackupError(Exception):
    """What went wrong, and what to do: printed, exit status 1."""


def sqlite_path(state: str) -> Path:
    if not state.startswith("sqlite:///"):
        raise BackupError(f"EVAP_STATE={state!r} is not an SQLite state file (sqlite:///PATH)")
    return Path(state[len("sqlite:///"):])


def _check(db: sqlite3.Connection, what: str) -> int:
    """The number of sessions in a state file; BackupError if it is not a sound one."""
    try:
        ok = db.execute("PRAGMA integrity_check").fetchone()[0]
        schema = db.execute("SELECT value FROM meta WHERE key = 'schema'").fetchone()
        n = db.execute("SELECT count(*) FROM sessions").fetchone()[0]
    except sqlite3.DatabaseError as exc:
        raise BackupError(f"{what} is not a state file of the service ({exc})") from None
    if ok != "ok" or schema is None:
        raise BackupError(f"{what} is not a sound state file (integrity check: {ok}, "
                          f"schema: {schema})")
    return n


def _copy(src: sqlite3.Connection, dest: Path) -> int:
    """Copy ``src`` into ``dest`` (written beside it, checked, then renamed): its sessions."""
    tmp = dest.with_name(dest.name + ".partial")
    tmp.unlink(missing_ok=True)
    out = sqlite3.connect(tmp)
    try:
        src.backup(out)
        out.execute("PRAGMA journal_mode=DELETE")  # one self-contained file
        n = _check(out, str(tmp))
    except BaseException:
        out.close()
        tmp.unlink(missing_ok=True)
        raise
    out.close()
    os.replace(tmp, dest)
    return n


def backup_sqlite(state: Path, out: Path) -> int:
    if not state.is_file():
        raise BackupError(f"no state file at {state}: is EVAP_STATE the service's?")
    if out.exists():
        raise BackupError(f"{out} exists: back up to a new file")
    src = sqlite3.connect(f"file:{state}?mode=ro", uri=True, timeout=30)
    try:
        return _copy(src, out)
    except sqlite3.Error as exc:
        raise BackupError(f"backup of {state} failed: {exc}") from None
    finally:
        src.close()


def restore_sqlite(backup: Path, state: Path) -> int:
    if not backup.is_file():
        raise BackupError(f"no backup at {backup}")
    if state.exists() or Path(f"{state}-wal").exists():
        raise BackupError(f"{state} exists: restore into a new path and point EVAP_STATE at "
                          "it, or stop the service and move the old file aside first")
    lock = Path(f"{state}.lock")
    if lock.exists():  # a service that holds it is running on this path
        fd = os.open(lock, os.O_RDWR)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise BackupError(f"a running service holds {lock}: stop it first") from None
        finally:
            os.close(fd)
    state.parent.mkdir(parents=True, exist_ok=True)
    src = sqlite3.connect(f"file:{backup}?mode=ro", uri=True)
    try:
        _check(src, str(backup))
        return _copy(src, state)
    finally:
        src.close()


def backup_redis(url: str, out: Path | None, timeout_s: float = 600.0) -> str:
    """BGSAVE on the server of ``url``, waited for; the RDB's path (copied to ``out``)."""
    import redis

    client = redis.Redis.from_url(url, socket_timeout=30)
    try:
        before = client.lastsave()
        try:
            client.bgsave()
        except redis.ResponseError as exc:  # one in progress already: wait, then ours
            if "in progress" not in str(exc):
                raise
            _wait_bgsave(client, time.monotonic() + timeout_s)
            before = client.lastsave()
            client.bgsave()
        _wait_bgsave(client, time.monotonic() + timeout_s)
        info = client.info("persistence")
        if info.get("rdb_last_bgsave_status") != "ok" or client.lastsave() < before:
            raise BackupError(f"the Redis server's BGSAVE failed ({info}): see its log")
        try:
            rdb = Path(client.config_get("dir")["dir"]) / client.config_get(
                "dbfilename")["dbfilename"]
        except redis.ResponseError:
            raise BackupError("the dump is written, but CONFIG is not allowed on this "
                              "server: it is where its 'dir' and 'dbfilename' say; or fetch "
                              "one with redis-cli -u URL --rdb FILE") from None
    except redis.RedisError as exc:
        raise BackupError(f"Redis at {url}: {exc}") from None
    finally:
        client.close()
    if out is None:
        return str(rdb)
    if not rdb.is_file():
        raise BackupError(f"the dump is {rdb} on the Redis server's machine, not here: copy it "
                          "from there, or fetch one with redis-cli -u URL --rdb FILE")
    if out.exists():
        raise BackupError(f"{out} exists: back up to a new file")
    shutil.copyfile(rdb, out.with_name(out.name + ".partial"))
    os.replace(out.with_name(out.name + ".partial"), out)
    return str(out)


def _wait_bgsave(client, deadline: float) -> None:
    while client.info("persistence").get("rdb_bgsave_in_progress"):
        if time.monotonic() > deadline:
            raise BackupError("the Redis server's BGSAVE did not finish in time")
        time.sleep(0.05)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m service.state.backup", description=DESCRIPTION,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    b = sub.add_parser("backup", help="copy the state store of a running (or stopped) service")
    b.add_argument("--state", default=os.environ.get("EVAP_STATE"),
                   help="the service's EVAP_STATE (default: $EVAP_STATE)")
    b.add_argument("--out", type=Path, help="the backup file to write (a new file; Redis: "
                   "optional, the RDB is copied there)")
    r = sub.add_parser("restore", help="write a backup to a new SQLite state path")
    r.add_argument("--from", dest="source", type=Path, required=True, help="the backup file")
    r.add_argument("--state", default=os.environ.get("EVAP_STATE"),
                   help="the new EVAP_STATE=sqlite:///PATH to write (default: $EVAP_STATE)")
    a = p.parse_args(argv)
    try:
        if not a.state:
            raise BackupError("give --state (the service's EVAP_STATE) or set EVAP_STATE")
        t0 = time.monotonic()
        if a.command == "backup" and a.state.startswith("redis://"):
            print(f"Redis state saved: {backup_redis(a.state, a.out)}")
        elif a.command == "backup":
            if a.out is None:
                raise BackupError("give --out FILE, the backup to write")
            n = backup_sqlite(sqlite_path(a.state), a.out)
            print(f"{n} sessions backed up from {a.state} to {a.out} "
                  f"({time.monotonic() - t0:.2f} s)")
        else:
            if a.state.startswith("redis://"):
                raise BackupError("a Redis state is restored by Redis: start a redis-server "
                                  "on the dump (--dir DIR --dbfilename FILE --appendonly no)")
            n = restore_sqlite(a.source, sqlite_path(a.state))
            print(f"{n} sessions restored from {a.source} to {a.state}: start the service "
                  f"with EVAP_STATE={a.state}")
    except BackupError as exc:
        print(f"service.state.backup: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
