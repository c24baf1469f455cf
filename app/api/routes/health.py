from fastapi import APIRouter, Request
from starlette.concurrency import run_in_threadpool

from app.api.deps import ServicesDep
from app.api.responses import errors
from app.schemas import HealthOut
from app.services import maps

router = APIRouter(tags=["health"])


@router.get("/health", response_model=HealthOut, summary="Liveness and what is loaded", responses=errors(500))
async def health(services: ServicesDep, request: Request) -> dict[str, object]:
    """Liveness with what is loaded: the database kind, the model versions, the number of maps,
    and whether the map-building worker runs in this process."""
    count = await run_in_threadpool(maps.count_maps, services)
    builder = getattr(request.app.state, "builder", None)
    return {
        "status": "ok",
        "database": services.database_kind,
        "models": services.pipeline.versions(),
        "maps": count,
        "worker": "in-process" if builder is not None else "external",
    }
