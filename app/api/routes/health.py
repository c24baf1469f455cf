from fastapi import APIRouter
from starlette.concurrency import run_in_threadpool

from app.api.deps import ServicesDep
from app.schemas import HealthOut
from app.services import maps

router = APIRouter(tags=["health"])


@router.get("/health", response_model=HealthOut)
async def health(services: ServicesDep) -> dict[str, object]:
    """Liveness with what is loaded: the database kind, the model versions, the number of maps."""
    count = await run_in_threadpool(maps.count_maps, services)
    return {
        "status": "ok",
        "database": services.database_kind,
        "models": services.pipeline.versions(),
        "maps": count,
    }
