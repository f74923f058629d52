"""``python -m clients.opcua_bridge MAP.toml``: the OPC UA bridge (SPEC 10).

A thin entry: the bridge is :mod:`clients.opcua.bridge`; the map file's format is in
:mod:`clients.opcua.mapfile` and docs/opcua.md.
"""

import sys

from clients.opcua.bridge import main

if __name__ == "__main__":
    sys.exit(main())
