"""Sessions: one drive of one vehicle. Frames are uploaded to them in batches."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, File, Form, Header, Response, UploadFile, status
from fastapi.responses import JSONResponse, PlainTextResponse

from app.api.deps import Access, PrincipalDep, ServicesDep
from app.schemas import IngestResponse, SessionCreate, SessionOut, TrajectoryOut
from app.services import access, ingest, maps

router = APIRouter(tags=["sessions"], dependencies=[Access])


@router.post("/v1/maps/{map_id}/sessions", status_code=status.HTTP_201_CREATED, response_model=SessionOut)
def create_session(map_id: int, body: SessionCreate, services: ServicesDep, who: PrincipalDep) -> dict[str, Any]:
    access.authorize(who, map_id=map_id, action="write")
    return maps.create_session(services, map_id=map_id, vehicle_id=body.vehicle_id, camera=body.camera.model_dump())


@router.get("/v1/sessions/{session_id}", response_model=SessionOut)
def get_session(session_id: int, services: ServicesDep, who: PrincipalDep) -> dict[str, Any]:
    access.authorize(who, map_id=access.map_of_session(services, session_id=session_id), action="read")
    return maps.get_session(services, session_id=session_id)


@router.post("/v1/sessions/{session_id}/frames", response_model=IngestResponse)
def upload_frames(
    session_id: int,
    services: ServicesDep,
    who: PrincipalDep,
    images: Annotated[list[UploadFile], File(description="PNG or JPEG frames, in order.")],
    meta: Annotated[str, Form(description='JSON {"frames": [{"index": int, "timestamp": float}, ...]}')],
    idempotency_key: Annotated[str | None, Header(max_length=255)] = None,
) -> Response:
    access.authorize(who, map_id=access.map_of_session(services, session_id=session_id), action="write")
    uploads = [ingest.Upload(filename=f.filename or f"image{k}", data=f.file.read()) for k, f in enumerate(images)]
    code, body = ingest.ingest_frames(
        services, session_id=session_id, uploads=uploads, meta=meta, idempotency_key=idempotency_key
    )
    return JSONResponse(status_code=code, content=body)


@router.get(
    "/v1/sessions/{session_id}/trajectory",
    response_model=TrajectoryOut,
    responses={200: {"content": {"text/plain": {}}, "description": "KITTI or TUM text, or JSON"}},
)
def get_trajectory(
    session_id: int, services: ServicesDep, who: PrincipalDep, format: Literal["kitti", "tum", "json"] = "json"
) -> Response:
    access.authorize(who, map_id=access.map_of_session(services, session_id=session_id), action="read")
    out = maps.trajectory(services, session_id=session_id, fmt=format)
    if isinstance(out, dict):
        return JSONResponse(out)
    return PlainTextResponse(out, media_type="text/plain")
