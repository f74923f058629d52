"""``python -m service.keys``: manage the access keys file (:mod:`service.access.command`)."""

from service.access.command import main

if __name__ == "__main__":
    raise SystemExit(main())
