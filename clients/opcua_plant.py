"""``python -m clients.opcua_plant``: simulated plants of the class served over OPC UA.

A thin entry: the plants and their server are :mod:`clients.opcua.plant`.
"""

import sys

from clients.opcua.plant import main

if __name__ == "__main__":
    sys.exit(main())
