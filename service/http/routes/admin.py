"""``POST /admin/model``: swap the meta-filter's model under load, windows kept.

The file is loaded beside the running model and checked (it loads, its meta.json is valid, it
keeps the window scheme, a dry step is finite); then every ``meta_filter`` session moves to it
between batcher rounds, its cache rebuilt from its window, while samples keep flowing: each
sample is answered by exactly one model. A file that fails a check is refused (422, the
reason) and nothing changes. A swap replaces one class's model (``plant``, default
``EVAP_DEFAULT_PLANT``), with a model of that class as declared now. ``kill -HUP`` does the
same with the default class's model file (``EVAP_MODEL`` for the evaporator). An admin
key's (without keys: a loopback client's, as every route).
"""

from __future__ import annotations

import time

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field

from service.core.errors import InvalidInputError, ModelNotLoadedError, UnknownPlantError
from service.core.swap import ModelRejectedError, SwapInProgressError
from service.http.errors import error_responses
from service.http.routes.deps import WRITE_ERRORS, AdminDep
from service.wire.schemas import PlantName

router = APIRouter(prefix="/admin", tags=["admin"])


class ModelSwap(BaseModel):
    model_config = ConfigDict(extra="forbid")

    path: str = Field(min_length=1, max_length=4096,
                      description="the TorchScript model file, on the service's machine")
    plant: PlantName | None = Field(None, description="the class whose model it replaces "
                                                      "(default: EVAP_DEFAULT_PLANT)")


class ModelSwapped(BaseModel):
    model: dict = Field(description="the model now answering: digest, path, training summary")
    previous: dict = Field(description="the model it replaced")
    sessions: int = Field(description="meta_filter sessions moved to it, windows kept")
    took_s: float


@router.post("/model", response_model=ModelSwapped,
             operation_id="swap_model",
             responses=error_responses(*WRITE_ERRORS, ModelRejectedError, SwapInProgressError,
                                       ModelNotLoadedError, InvalidInputError,
                                       UnknownPlantError))
async def swap_model(body: ModelSwap, request: Request, _who: AdminDep) -> JSONResponse:
    """Load, check and swap to the model file at ``path``; answers once every session is on
    it. Refused with the reason (nothing changed) if the file fails a check."""
    backends = request.app.state.backends
    metrics = request.app.state.metrics
    plant = backends.plants.get(body.plant).name
    previous = backends.model_of(plant)
    meta = backends.find("meta_filter", plant)
    t0 = time.perf_counter()
    try:
        model = await backends.swap_model(body.path, plant)
    except ModelRejectedError:
        metrics.model_swaps.labels(outcome="refused").inc()
        raise
    metrics.model_swaps.labels(outcome="swapped").inc()
    return JSONResponse({"model": model, "previous": previous,
                         "sessions": meta.n_sessions if meta is not None else 0,
                         "took_s": round(time.perf_counter() - t0, 3)})
