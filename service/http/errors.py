"""The HTTP side of :mod:`service.core.errors`: the exception handlers, the routes' ``responses=``
and the OpenAPI rewrite, so that every error a client sees is ``{"error", "detail"}``
(:class:`~service.core.errors.ErrorOut`) with its status and headers, and the document says so.

Routes declare the errors they raise with :func:`error_responses`, so the OpenAPI document
says, per status, which kinds come back and in what shape (and a 401's ``WWW-Authenticate``
header); FastAPI's default 422 (``HTTPValidationError``, a body this service never sends) is
replaced by that shape everywhere. Imports FastAPI and :mod:`service.core.errors`; the core never
imports this module.
"""

from __future__ import annotations

from collections import defaultdict

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException

from service.core.errors import (
    VALIDATION_ERRORS,
    ErrorOut,
    EvapError,
    MalformedJSONError,
    error_body,
    from_validation,
)


def error_responses(*errors: type[EvapError]) -> dict[int | str, dict]:
    """``responses=`` of a route that raises ``errors``: per status, :class:`ErrorOut` and the
    kinds that status carries."""
    kinds: dict[int, list[str]] = defaultdict(list)
    headers: dict[int, dict] = defaultdict(dict)
    for e in errors:
        if e.kind not in kinds[e.status]:
            kinds[e.status].append(e.kind)
        for name in e.headers or {}:
            headers[e.status][name] = {"schema": {"type": "string"},
                                       "description": f"sent with {e.kind}"}
    out: dict[int | str, dict] = {}
    for status, k in sorted(kinds.items()):
        out[status] = {"model": ErrorOut, "description": "error: " + ", ".join(k)}
        if headers[status]:
            out[status]["headers"] = headers[status]
    return out




# Kinds of the errors Starlette and FastAPI raise themselves (a body that is not UTF-8, an
# unknown path, a wrong method).
_HTTP_KINDS = {400: MalformedJSONError.kind, 404: "not_found", 405: "method_not_allowed"}


def install_handlers(app: FastAPI) -> None:
    """Map :class:`EvapError`, request validation errors and Starlette's own HTTP errors to
    ``{"error", "detail"}``."""

    @app.exception_handler(EvapError)
    async def _evap(request: Request, exc: EvapError) -> JSONResponse:
        _count(request, exc.kind)
        return JSONResponse(error_body(exc.kind, exc.detail), status_code=exc.status,
                            headers=exc.headers)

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
                    # every error is JSON, whatever the route's own media type (a 401 of
                    # /metrics is not text/plain, nor one of an event stream text/event-stream)
                    if status[:1] in "45":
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
