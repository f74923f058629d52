"""``/sessions``: create, list, read, delete a session; post one sample or a batch.

Every route takes its access dependency (``ReaderDep``/``WriterDep``) and looks sessions up
in the caller's scope: another tenant's session answers as an unknown one. Bodies are read
raw and parsed after the access check, so a refused request is a 401/403 whatever its body.
"""

from __future__ import annotations

from fastapi import APIRouter, Request, Response
from fastapi.responses import JSONResponse
from pydantic import TypeAdapter, ValidationError

from service.core.errors import (
    BackloggedError,
    BatchTooLargeError,
    InternalError,
    InvalidInputError,
    InvalidParamsError,
    MalformedJSONError,
    ModelNotLoadedError,
    NonFiniteEstimateError,
    SessionExistsError,
    ShuttingDownError,
    TooManySessionsError,
    UnknownBackendError,
    UnknownPlantError,
    UnknownSessionError,
    from_validation,
)
from service.core.plants import ServedPlants
from service.http.errors import error_responses
from service.http.routes.deps import READ_ERRORS, WRITE_ERRORS, ReaderDep, StoreDep, WriterDep
from service.http.samples import apply_samples
from service.wire.codec import session_created, session_info
from service.wire.schemas import (
    EstimateOut,
    EstimatesOut,
    Sample,
    SampleBatch,
    SessionCreate,
    SessionInfo,
    SessionList,
    SessionOut,
)

router = APIRouter(prefix="/sessions", tags=["sessions"])

_CREATE_ERRORS = error_responses(*WRITE_ERRORS, MalformedJSONError, InvalidInputError,
                                 UnknownPlantError, UnknownBackendError,
                                 InvalidParamsError, SessionExistsError, TooManySessionsError,
                                 ModelNotLoadedError, ShuttingDownError, InternalError)
_SESSION_ERRORS = error_responses(*READ_ERRORS, UnknownSessionError, InvalidInputError)
_DELETE_ERRORS = error_responses(*WRITE_ERRORS, UnknownSessionError, InvalidInputError)
_SAMPLE_ERRORS = error_responses(*WRITE_ERRORS, MalformedJSONError, InvalidInputError,
                                 NonFiniteEstimateError, UnknownSessionError, BatchTooLargeError,
                                 BackloggedError, ShuttingDownError, InternalError)


_CREATE = TypeAdapter(SessionCreate)


def _ref(name: str) -> dict:
    """A body's schema by reference (see :func:`body_schemas`)."""
    return {"$ref": f"#/components/schemas/{name}"}


@router.post("", status_code=201, response_model=SessionOut, responses=_CREATE_ERRORS,
             operation_id="create_session",
             openapi_extra={"requestBody": {"required": False, "content": {
                 "application/json": {"schema": _ref("SessionCreate")}}}})
async def create_session(request: Request, store: StoreDep, who: WriterDep) -> JSONResponse:
    """Open a session of a plant class (``GET /plants``; default ``EVAP_DEFAULT_PLANT``) on
    a backend (``meta_filter``, ``ekf``, ``ekf_augmented``). With keys,
    its id is ``<tenant>.<session_id>`` (the caller's tenant; ``<tenant>.<uuid4 hex>``
    without ``session_id``), as the answer says."""
    raw = await request.body()
    try:
        body = _CREATE.validate_json(raw) if raw else None
    except ValidationError as exc:
        raise from_validation(exc.errors()) from None
    body = body or SessionCreate()
    store.intake.check()
    s = await store.opened(store.create(body.backend, body.params, body.session_id,
                                        tenant=who.tenant, plant=body.plant))
    return JSONResponse(session_created(s), status_code=201)


@router.get("", response_model=SessionList, responses=error_responses(*READ_ERRORS),
            operation_id="list_sessions")
async def list_sessions(store: StoreDep, who: ReaderDep) -> dict:
    """The ids of the caller's sessions (an admin's: every session)."""
    return {"sessions": store.ids(who.scope)}


@router.get("/{session_id}", response_model=SessionInfo, responses=_SESSION_ERRORS,
            operation_id="get_session")
async def get_session(session_id: str, store: StoreDep, who: ReaderDep) -> JSONResponse:
    """Session info and its last estimate ``x_hat[k|k]`` with ``x_std``."""
    return JSONResponse(session_info(store.get(session_id, who.scope)))


@router.delete("/{session_id}", status_code=204, responses=_DELETE_ERRORS,
               operation_id="delete_session")
async def delete_session(session_id: str, store: StoreDep, who: WriterDep) -> Response:
    store.delete(session_id, who.scope)
    return Response(status_code=204)


def body_schemas(served: ServedPlants | None = None) -> dict[str, dict]:
    """The request bodies' JSON schemas, for the document's components: the routes read the
    raw body, so FastAPI does not put them there itself, and an inline body would make a
    generated client name its class after the operation (``PostSamplesSampleBatch``).

    With ``served``, the schemas are this service's: ``plant`` one of its classes, a sample's
    ``u`` and ``y`` as long as theirs can be (each session checks its own class's)."""
    ref = "#/components/schemas/{model}"
    batch = SampleBatch.model_json_schema(ref_template=ref)
    batch.pop("$defs", None)
    out = {"SessionCreate": SessionCreate.model_json_schema(ref_template=ref),
           "Sample": Sample.model_json_schema(ref_template=ref), "SampleBatch": batch}
    if served is not None:
        names = served.names()
        for schema in out.values():
            plant = schema["properties"].get("plant")
            if plant is not None:
                plant["anyOf"][0] = {"type": "string", "enum": names}
        classes = served.classes.values()
        for key, n in (("u", [pc.nu for pc in classes]), ("y", [pc.ny for pc in classes])):
            vector = out["Sample"]["properties"][key]
            vector["minItems"], vector["maxItems"] = min(n), max(n)
    return out


@router.post("/{session_id}/samples", response_model=EstimateOut | EstimatesOut,
             responses=_SAMPLE_ERRORS, operation_id="post_samples",
             openapi_extra={"requestBody": {"required": True, "content": {
                 "application/json": {"schema": {"oneOf": [_ref("Sample"),
                                                           _ref("SampleBatch")]}}}}})
async def post_samples(session_id: str, request: Request, who: WriterDep) -> JSONResponse:
    """Apply ``{"u", "y"}`` -> ``{"k", "x_hat", "x_std"}``, or ``{"samples": [...]}`` ->
    ``{"estimates": [...]}``, in arrival order. A sample that fails is not applied.

    Requests reach :func:`service.http.samples.apply_samples` through
    :mod:`service.http.fastpath` (this route is what the OpenAPI document describes; the
    answers and errors are the same either way).
    """
    return JSONResponse(await apply_samples(request.app.state.store, session_id,
                                            await request.body(), who.scope))
