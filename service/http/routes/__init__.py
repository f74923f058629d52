"""FastAPI routers, one per resource (``sessions``, ``events``, ``dashboard``, ``admin``,
``health``: healthz, readyz, metrics) and :mod:`.deps`, the dependencies they share."""
