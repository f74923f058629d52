"""HTTP routers, one per resource: ``sessions`` and ``health`` (healthz, readyz, metrics)."""
