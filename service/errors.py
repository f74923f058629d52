"""One exception hierarchy for the service, mapped to HTTP status and JSON in one place.

Every error response is ``{"error": kind, "detail": message}`` (:class:`ErrorOut`). The same
``kind`` strings label the ``evap_errors_total`` metric and the Zenoh ``evap/<id>/error``
messages, and ``clients.client`` maps them back to typed exceptions. Routes declare the errors
they raise with :func:`error_responses`, so the OpenAPI document says, per status, which kinds
come back and in what shape; FastAPI's default 422 (``HTTPValidationError``, a body this
service never sends) is replaced by that shape everywhere.
"""

from __future__ import annotations

from collections import defaultdict

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field
from starlette.exceptions import HTTPException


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


class ErrorOut(BaseModel):
    """The body of every error response."""

    error: str = Field(description="the kind of error, e.g. 'unknown_session'")
    detail: str = Field(description="what is wrong, for a person")


# Request validation (body, path, query) fails as one of these, whatever the route.
VALIDATION_ERRORS: tuple[type[EvapError], ...] = (InvalidInputError, MalformedJSONError)


def error_responses(*errors: type[EvapError]) -> dict[int | str, dict]:
    """``responses=`` of a route that raises ``errors``: per status, :class:`ErrorOut` and the
    kinds that status carries."""
    kinds: dict[int, list[str]] = defaultdict(list)
    for e in errors:
        if e.kind not in kinds[e.status]:
            kinds[e.status].append(e.kind)
    return {status: {"model": ErrorOut, "description": "error: " + ", ".join(k)}
            for status, k in sorted(kinds.items())}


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


# Kinds of the errors Starlette and FastAPI raise themselves (a body that is not UTF-8, an
# unknown path, a wrong method).
_HTTP_KINDS = {400: MalformedJSONError.kind, 404: "not_found", 405: "method_not_allowed"}


def install_handlers(app: FastAPI) -> None:
    """Map :class:`EvapError`, request validation errors and Starlette's own HTTP errors to
    ``{"error", "detail"}``."""

    @app.exception_handler(EvapError)
    async def _evap(request: Request, exc: EvapError) -> JSONResponse:
        _count(request, exc.kind)
        return JSONResponse(error_body(exc.kind, exc.detail), status_code=exc.status)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        err = from_validation(list(exc.errors()))
        _count(request, err.kind)
        return JSONResponse(error_body(err.kind, err.detail), status_code=err.status)

    @app.exception_handler(HTTPException)
    async def _http(request: Request, exc: HTTPException) -> JSONResponse:
        kind = _HTTP_KINDS.get(exc.status_code, "http_error")
        _count(request, kind)
        return JSONResponse(error_body(kind, str(exc.detail)), status_code=exc.status_code,
                            headers=exc.headers)

    _document_validation_errors(app)


def _document_validation_errors(app: FastAPI) -> None:
    """Make the OpenAPI document tell the truth about errors. Where FastAPI documents its
    default 422 ``HTTPValidationError``, the handler above answers :class:`ErrorOut` (422
    ``invalid_input``; 400 ``malformed_json`` too for a body that is not JSON), and every
    error response comes from these handlers, so one documented without a body is an
    :class:`ErrorOut` too."""
    generate = app.openapi
    default_ref = "#/components/schemas/HTTPValidationError"
    content = {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorOut"}}}
    validation = {str(status): {"description": r["description"], "content": content}
                  for status, r in error_responses(*VALIDATION_ERRORS).items()}

    def openapi() -> dict:
        if app.openapi_schema is not None:
            return app.openapi_schema
        schema = generate()  # FastAPI caches it in app.openapi_schema: edited once, here
        for path in schema.get("paths", {}).values():
            for op in path.values():
                responses = op.get("responses", {})
                default = responses.get("422", {}).get("content", {}).get("application/json", {})
                if default.get("schema", {}).get("$ref") == default_ref:
                    del responses["422"]
                    for status, r in validation.items():
                        if status == "422" or "requestBody" in op:  # 400: a body to parse
                            responses.setdefault(status, r)
                for status, r in responses.items():
                    if status[:1] in "45" and "content" not in r:
                        r["content"] = content
        schemas = schema.setdefault("components", {}).setdefault("schemas", {})
        schemas.pop("HTTPValidationError", None)
        schemas.pop("ValidationError", None)
        schemas["ErrorOut"] = ErrorOut.model_json_schema()
        return schema

    app.openapi = openapi


def _count(request: Request, kind: str) -> None:
    metrics = getattr(request.app.state, "metrics", None)
    if metrics is not None:
        metrics.errors.labels(kind=kind, transport="http").inc()
