"""The service's one exception hierarchy: plain data, no web framework.

An :class:`EvapError` carries a ``kind`` (``"unknown_session"``, ...), the HTTP ``status`` it
answers with, a ``detail`` for a person, and optional response ``headers``
(``WWW-Authenticate`` of a 401). The same ``kind`` strings label the ``evap_errors_total``
metric and the Zenoh ``evap/<id>/error`` messages, and ``clients.client`` maps them back to
typed exceptions. Every error body is ``{"error": kind, "detail": message}``
(:class:`ErrorOut`, :func:`error_body`).

The core (sessions, batching, backends, the Zenoh bridge) imports this module only; the HTTP
side (handlers, the OpenAPI rewrite, ``responses=`` of the routes) is
:mod:`service.http.errors`. This module imports pydantic and nothing of the service.
"""

from __future__ import annotations

from pydantic import BaseModel, Field


class EvapError(Exception):
    """Base of every error the service reports to a client."""

    status = 400
    kind = "bad_request"
    headers: dict[str, str] | None = None  # response headers the error needs, if any

    def __init__(self, detail: str, headers: dict[str, str] | None = None):
        super().__init__(detail)
        self.detail = detail
        if headers is not None:
            self.headers = headers


class InvalidInputError(EvapError):
    """A request body that is not what the schema says (lengths, types, NaN/inf)."""

    status, kind = 422, "invalid_input"


class MalformedJSONError(EvapError):
    """A body that is not JSON at all."""

    status, kind = 400, "malformed_json"


class UnknownBackendError(EvapError):
    status, kind = 422, "unknown_backend"


class UnknownPlantError(EvapError):
    """A plant class the service does not serve (EVAP_PLANTS)."""

    status, kind = 422, "unknown_plant"


class InvalidParamsError(EvapError):
    """Unknown, non-finite or non-positive parameters, or parameters a backend does not take."""

    status, kind = 422, "invalid_params"


class BatchTooLargeError(EvapError):
    status, kind = 413, "batch_too_large"


class BodyTooLargeError(EvapError):
    """A request body (or a Zenoh payload) over its limit (``EVAP_MAX_BODY_BYTES``): refused
    while it is read, the rest never read; the connection is closed."""

    status, kind = 413, "body_too_large"
    headers = {"Connection": "close"}


class BodyTimeoutError(EvapError):
    """A request body that did not arrive whole within ``EVAP_BODY_TIMEOUT_S``."""

    status, kind = 408, "body_timeout"
    headers = {"Connection": "close"}


class UnknownSessionError(EvapError):
    status, kind = 404, "unknown_session"


class SessionExistsError(EvapError):
    status, kind = 409, "session_exists"


class NonFiniteEstimateError(EvapError):
    """The sample drove the estimate to NaN/inf: not applied, the session is unchanged."""

    status, kind = 422, "non_finite_estimate"


class TooManySessionsError(EvapError):
    status, kind = 503, "too_many_sessions"


class ModelNotLoadedError(EvapError):
    status, kind = 503, "model_not_loaded"


class ShuttingDownError(EvapError):
    status, kind = 503, "shutting_down"


class BackloggedError(EvapError):
    """Too many samples of one session queued and not yet applied (bounded memory)."""

    status, kind = 429, "backlog_full"


class InternalError(EvapError):
    status, kind = 500, "internal"


class UnauthorizedError(EvapError):
    """No key, an unknown, revoked or malformed key (or, without keys, a client beyond
    loopback). RFC 6750: the answer names the scheme, ``Bearer``."""

    status, kind = 401, "unauthorized"
    headers = {"WWW-Authenticate": 'Bearer realm="evap"'}


class ForbiddenError(EvapError):
    """A valid key whose role is too low for the request."""

    status, kind = 403, "forbidden"
    headers = {"WWW-Authenticate": 'Bearer realm="evap", error="insufficient_scope"'}


class ErrorOut(BaseModel):
    """The body of every error response."""

    error: str = Field(description="the kind of error, e.g. 'unknown_session'")
    detail: str = Field(description="what is wrong, for a person")


# Request validation (body, path, query) fails as one of these, whatever the route.
VALIDATION_ERRORS: tuple[type[EvapError], ...] = (InvalidInputError, MalformedJSONError)


BODY_TAGS = ("sample", "batch")  # tags of the one-sample | batch union (routers.sessions)


def error_body(kind: str, detail: str) -> dict[str, str]:
    return {"error": kind, "detail": detail}


def validation_message(errors: list[dict]) -> str:
    """Name each failing field and say why, WITHOUT echoing the input (it may hold NaN)."""
    parts = []
    for e in errors[:10]:
        loc = tuple(e.get("loc", ()))
        if loc[:1] == ("body",):
            loc = loc[1:]
        if len(loc) > 1 and loc[0] in BODY_TAGS:  # the union tag of a samples body
            loc = loc[1:]
        loc = ".".join(str(p) for p in loc) or "body"
        parts.append(f"{loc}: {e.get('msg', 'invalid')}")
    if len(errors) > 10:
        parts.append(f"... and {len(errors) - 10} more")
    return "; ".join(parts)


def from_validation(errors: list[dict]) -> EvapError:
    """A pydantic/FastAPI error list -> the service error (malformed JSON or invalid input)."""
    if any(e.get("type") == "json_invalid" for e in errors):
        return MalformedJSONError("request body is not valid JSON")
    return InvalidInputError(validation_message(errors))


