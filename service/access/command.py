"""Manage the service's access keys file (``EVAP_API_KEYS``).

    python -m service.keys add plant-a --role writer --file keys.txt   # prints the key, once
    python -m service.keys list --file keys.txt
    python -m service.keys revoke 3f9c2a71 --file keys.txt              # a key id from list
    python -m service.keys revoke --tenant plant-a --file keys.txt      # every key of a tenant

The file holds ``tenant role sha256hex`` lines (``#`` comments): the key itself is printed
once, on standard output alone, and never stored. Roles: ``reader`` (list, read, events,
dashboard, metrics of its tenant's sessions) < ``writer`` (also create, post samples,
delete) < ``admin`` (all of it, every tenant). After ``revoke``, send the service SIGHUP
(``kill -HUP <pid>``): it re-reads the file and the key stops working, no restart needed.
``--file`` defaults to ``$EVAP_API_KEYS``.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from service.access.keyfile import KeySet, KeysFileError, Role, add_key, revoke


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m service.keys", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--file", default=os.environ.get("EVAP_API_KEYS"),
                    help="the keys file (default: $EVAP_API_KEYS)")
    sub = ap.add_subparsers(dest="command", required=True)
    add = sub.add_parser("add", help="make a key for TENANT; prints it once")
    add.add_argument("tenant", help="1 to 31 letters, digits, '_' or '-' (no '.')")
    add.add_argument("--role", required=True, choices=[r.name for r in Role])
    add.add_argument("--note", default="", help="a comment kept on the key's line")
    sub.add_parser("list", help="tenant, role and id of every key (never the key)")
    rev = sub.add_parser("revoke", help="remove a key (by id) or every key of a tenant")
    rev.add_argument("key_id", nargs="?", help="at least 8 hex digits of an id from list")
    rev.add_argument("--tenant", help="revoke every key of this tenant")
    # --file after the subcommand too: `python -m service.keys add t --role r --file f`
    for p in (add, sub.choices["list"], rev):
        p.add_argument("--file", dest="file_", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    path = a.file_ or a.file
    if not path:
        ap.error("no keys file: pass --file PATH or set EVAP_API_KEYS")
    path = Path(path)
    try:
        if a.command == "add":
            key = add_key(path, a.tenant, Role[a.role], a.note)
            print(key)
            print(f"added a {a.role} key of tenant {a.tenant!r} to {path}; it is shown only "
                  "now (send the service SIGHUP to load it)", file=sys.stderr)
        elif a.command == "list":
            if not path.exists():
                print(f"{path}: no keys file", file=sys.stderr)
                return 1
            for e in KeySet.load(path).entries:
                print(f"{e.tenant}\t{e.role.name}\t{e.key_id}\t{e.note}")
        else:
            if (a.key_id is None) == (a.tenant is None):
                ap.error("revoke takes a key id or --tenant TENANT (one of the two)")
            gone = revoke(path, a.key_id, a.tenant)
            if not gone:
                print("no such key: nothing revoked", file=sys.stderr)
                return 1
            for e in gone:
                print(f"revoked {e.tenant}\t{e.role.name}\t{e.key_id}", file=sys.stderr)
            print("send the service SIGHUP (kill -HUP <pid>) to apply it", file=sys.stderr)
    except KeysFileError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a folder that cannot be made, a file that cannot be written
        print(f"error: {path}: {exc.strerror}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
