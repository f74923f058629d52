"""The evap-metafilter service (``service.app:app``).

``__version__`` is the product's version, the one pyproject.toml declares (a test holds them
equal); the OpenAPI document and the first log line report it.
"""

__version__ = "0.3.2"
