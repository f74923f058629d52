"""One exception hierarchy for the service, mapped to HTTP status and JSON in one place.

Every error response is ``{"error": kind, "detail": message}``. The same ``kind`` strings label
the ``evap_errors_total`` metric and the Zenoh ``evap/<id>/error`` messages, and
``clients.client`` maps them back to typed exceptions.
"""

from __future__ import annotations

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse


class EvapError(Exception):
    """Base of every error the service reports to a client."""

    status = 400
    kind = "bad_request"

    def __init__(self, detail: str):
        super().__init__(detail)
        self.detail = detail


class InvalidInputError(EvapError):
    """A request body that is not what the schema says (lengths, types, NaN/inf)."""

    status, kind = 422, "invalid_input"


class MalformedJSONError(EvapError):
    """A body that is not JSON at all."""

    status, kind = 400, "malformed_json"


class UnknownBackendError(EvapError):
    status, kind = 422, "unknown_backend"


class InvalidParamsError(EvapError):
    """Unknown, non-finite or non-positive parameters, or parameters a backend does not take."""

    status, kind = 422, "invalid_params"


class BatchTooLargeError(EvapError):
    status, kind = 413, "batch_too_large"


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


def install_handlers(app: FastAPI) -> None:
    """Map :class:`EvapError` and request validation errors to ``{"error", "detail"}``."""

    @app.exception_handler(EvapError)
    async def _evap(request: Request, exc: EvapError) -> JSONResponse:
        _count(request, exc.kind)
        return JSONResponse(error_body(exc.kind, exc.detail), status_code=exc.status)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        err = from_validation(list(exc.errors()))
        _count(request, err.kind)
        return JSONResponse(error_body(err.kind, err.detail), status_code=err.status)


def _count(request: Request, kind: str) -> None:
    metrics = getattr(request.app.state, "metrics", None)
    if metrics is not None:
        metrics.errors.labels(kind=kind, transport="http").inc()
