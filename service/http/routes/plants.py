"""``GET /plants``: the plant classes this service serves (SPEC 11.2).

Each with its names, units and physical ranges, parameters, input band, and the backends that
serve it: ``meta_filter`` only where its model is loaded (its model, or why there is none).
"""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse

from service.core.plants import describe
from service.http.errors import error_responses
from service.http.routes.deps import READ_ERRORS, BackendsDep, ReaderDep
from service.wire.schemas import PlantList

router = APIRouter(tags=["plants"])


@router.get("/plants", response_model=PlantList, responses=error_responses(*READ_ERRORS),
            operation_id="list_plants")
async def list_plants(backends: BackendsDep, _who: ReaderDep) -> JSONResponse:
    """The plant classes served, the default first-named: open a session of one with
    ``POST /sessions {"plant": NAME}``."""
    served = backends.plants
    out = []
    for name, pc in served.classes.items():
        out.append({**describe(pc), "default": name == served.default,
                    "backends": backends.names(name), "model": backends.model_of(name),
                    "model_error": backends.model_errors[name]})
    return JSONResponse({"plants": out})
