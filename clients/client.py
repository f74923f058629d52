"""``EvapClient``: the service's REST API from Python (httpx), with typed exceptions.

    from clients.client import EvapClient
    with EvapClient("http://127.0.0.1:8000") as c:
        sid = c.create("ekf", params={"UA2": 7.1})["session_id"]
        est = c.post(sid, u=[191.7, 215.9], y=[49.7])      # {"k", "x_hat", "x_std"}
        many = c.post_many(sid, U, Y)                      # U (n, 2), Y (n, 1)

Every error response ``{"error": kind, "detail": ...}`` is raised as the subclass of
:class:`EvapClientError` for its kind (or, failing that, its status), in one function,
:func:`error_from_response`.

A service with access keys (SPEC 7) wants ``Authorization: Bearer <key>``: pass
``api_key=`` or set ``EVAP_API_KEY``. A 401 is :class:`AuthenticationError`, a 403
:class:`PermissionDeniedError`; both say what to do. With keys, a session's id is
``<tenant>.<name>``: use the ``session_id`` that ``create`` answers.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Sequence
from typing import Any

import httpx

DEFAULT_URL = "http://127.0.0.1:8000"


class EvapClientError(Exception):
    """An error the service reported: HTTP ``status``, ``kind`` and ``detail`` (its message)."""

    def __init__(self, detail: str, status: int | None = None, kind: str | None = None):
        super().__init__(f"{kind or 'error'} ({status}): {detail}" if status else detail)
        self.detail, self.status, self.kind = detail, status, kind


class InvalidInputError(EvapClientError):
    """A sample or body the service refused (lengths, NaN/inf, non-numbers, malformed JSON)."""


class InvalidParamsError(InvalidInputError):
    pass


class UnknownBackendError(InvalidInputError):
    pass


class UnknownPlantError(InvalidInputError):
    """A plant class the service does not serve (``plants()`` lists those it does)."""


class NonFiniteEstimateError(EvapClientError):
    """The sample would make the estimate non-finite; it was not applied."""


class BatchTooLargeError(EvapClientError):
    pass


class UnknownSessionError(EvapClientError):
    pass


class SessionExistsError(EvapClientError):
    pass


class ServiceUnavailableError(EvapClientError):
    """503 or 429: the service cannot take this now (no model, full, busy, shutting down)."""


class ModelNotLoadedError(ServiceUnavailableError):
    pass


class TooManySessionsError(ServiceUnavailableError):
    pass


class BackloggedError(ServiceUnavailableError):
    pass


class ServerError(EvapClientError):
    pass


class AuthenticationError(EvapClientError):
    """401: no key, or one the service does not know (revoked, mistyped)."""

    def __init__(self, detail: str, status: int | None = None, kind: str | None = None):
        super().__init__(f"{detail} -- pass the key as EvapClient(..., api_key=KEY) or set "
                         "EVAP_API_KEY; an operator makes one with python -m service.keys add",
                         status, kind)


class PermissionDeniedError(EvapClientError):
    """403: a valid key whose role does not allow this (a reader that writes)."""

    def __init__(self, detail: str, status: int | None = None, kind: str | None = None):
        super().__init__(f"{detail} -- ask the operator for a key with the role this needs "
                         "(writer to create, post and delete)", status, kind)


_BY_KIND: dict[str, type[EvapClientError]] = {
    "invalid_input": InvalidInputError, "malformed_json": InvalidInputError,
    "invalid_params": InvalidParamsError, "unknown_backend": UnknownBackendError,
    "unknown_plant": UnknownPlantError,
    "non_finite_estimate": NonFiniteEstimateError, "batch_too_large": BatchTooLargeError,
    "unknown_session": UnknownSessionError, "session_exists": SessionExistsError,
    "model_not_loaded": ModelNotLoadedError, "too_many_sessions": TooManySessionsError,
    "backlog_full": BackloggedError, "shutting_down": ServiceUnavailableError,
    "internal": ServerError, "unauthorized": AuthenticationError,
    "forbidden": PermissionDeniedError,
}
_BY_STATUS: dict[int, type[EvapClientError]] = {
    400: InvalidInputError, 401: AuthenticationError, 403: PermissionDeniedError,
    404: UnknownSessionError, 409: SessionExistsError,
    413: BatchTooLargeError, 422: InvalidInputError, 429: BackloggedError,
    503: ServiceUnavailableError,
}


def error_from_response(r: httpx.Response) -> EvapClientError:
    """The typed exception of an error response: by its ``kind``, else by its status."""
    try:
        body = r.json()
        kind, detail = body.get("error"), str(body.get("detail", r.text))
    except (ValueError, AttributeError):
        kind, detail = None, r.text or r.reason_phrase
    cls = _BY_KIND.get(kind) or _BY_STATUS.get(r.status_code) or (
        ServerError if r.status_code >= 500 else EvapClientError)
    return cls(detail, status=r.status_code, kind=kind)


def _finite_list(v: Sequence[float] | Any, what: str) -> list[float]:
    """``v`` as finite floats: NaN/inf cannot be sent as JSON, so refuse them here (the
    service checks the lengths against the session's class)."""
    out = [float(x) for x in (v.tolist() if hasattr(v, "tolist") else v)]
    if not out or not all(math.isfinite(x) for x in out):
        raise InvalidInputError(f"{what} must be finite numbers, got {out}")
    return out


class EvapClient:
    """Synchronous client of one service (``base_url``); a context manager. ``api_key``
    (default ``$EVAP_API_KEY``) is sent as ``Authorization: Bearer``."""

    def __init__(self, base_url: str = DEFAULT_URL, timeout: float = 30.0,
                 client: httpx.Client | None = None, api_key: str | None = None):
        api_key = api_key if api_key is not None else os.environ.get("EVAP_API_KEY") or None
        headers = {"Authorization": f"Bearer {api_key.strip()}"} if api_key else {}
        self._http = client or httpx.Client(base_url=base_url, timeout=timeout, headers=headers)
        if client is not None and headers:
            self._http.headers.update(headers)

    def __enter__(self) -> EvapClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def _call(self, method: str, path: str, body: dict | None = None) -> Any:
        content = None if body is None else json.dumps(body, allow_nan=False)
        headers = {} if body is None else {"content-type": "application/json"}
        r = self._http.request(method, path, content=content, headers=headers)
        if r.status_code >= 400:
            raise error_from_response(r)
        return None if r.status_code == 204 else r.json()

    def create(self, backend: str | None = None, params: dict[str, float] | None = None,
               session_id: str | None = None, plant: str | None = None) -> dict:
        """Open a session of class ``plant`` (default: the service's default class); returns
        ``{"session_id", "plant", "backend", "params", "k", ...}``."""
        body = {k: v for k, v in (("plant", plant), ("backend", backend), ("params", params),
                                  ("session_id", session_id)) if v is not None}
        return self._call("POST", "/sessions", body)

    def post(self, session_id: str, u: Sequence[float], y: Sequence[float]) -> dict:
        """One sample ``u`` (nu,), ``y`` (ny,) of the session's class -> ``{"k", "x_hat",
        "x_std"}`` (``x_std``: one standard deviation)."""
        return self._call("POST", f"/sessions/{session_id}/samples",
                          {"u": _finite_list(u, "u"), "y": _finite_list(y, "y")})

    def post_many(self, session_id: str, U: Iterable, Y: Iterable) -> list[dict]:
        """Samples ``U`` (n, nu), ``Y`` (n, ny) in one request -> n estimates, in order."""
        samples = [{"u": _finite_list(u, "u"), "y": _finite_list(y, "y")}
                   for u, y in zip(U, Y, strict=True)]
        return self._call("POST", f"/sessions/{session_id}/samples",
                          {"samples": samples})["estimates"]

    def get(self, session_id: str) -> dict:
        """Session info with the last estimate (``"estimate"``: ``k``, ``x_hat``, ``x_std``)."""
        return self._call("GET", f"/sessions/{session_id}")

    def delete(self, session_id: str) -> None:
        self._call("DELETE", f"/sessions/{session_id}")

    def sessions(self) -> list[str]:
        return self._call("GET", "/sessions")["sessions"]

    def plants(self) -> list[dict]:
        """The plant classes the service serves: names, units, ranges, band, backends."""
        return self._call("GET", "/plants")["plants"]

    def ready(self) -> dict:
        """``/readyz`` whatever its status (it says what is not ready)."""
        return self._http.get("/readyz").json()
