"""Sessions: one drive of one vehicle. Frames are uploaded to them in batches."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, File, Form, Header, Query, Request, Response, UploadFile, status
from fastapi.responses import JSONResponse, PlainTextResponse

from app.api.deps import Access, PrincipalDep, ServicesDep
from app.api.responses import created, errors, set_location
from app.schemas import IngestResponse, SessionCreate, SessionList, SessionOut, TrajectoryOut
from app.services import access, ingest, maps

router = APIRouter(tags=["sessions"], dependencies=[Access], responses=errors(401, 422))


@router.post(
    "/v1/maps/{map_id}/sessions",
    status_code=status.HTTP_201_CREATED,
    response_model=SessionOut,
    summary="Start a session (one drive) in a map",
    responses={**created("session"), **errors(404, 413)},
)
def create_session(
    map_id: int, body: SessionCreate, services: ServicesDep, who: PrincipalDep, request: Request, response: Response
) -> dict[str, Any]:
    """A new drive of one vehicle with its camera; its frames are uploaded to /v1/sessions/{id}/frames."""
    access.authorize(who, map_id=map_id, action="write")
    made = maps.create_session(services, map_id=map_id, vehicle_id=body.vehicle_id, camera=body.camera.model_dump())
    set_location(request, response, "get_session", session_id=made["id"])
    return made


@router.get(
    "/v1/maps/{map_id}/sessions", response_model=SessionList, summary="List a map's sessions", responses=errors(404)
)
def list_sessions(
    map_id: int,
    services: ServicesDep,
    who: PrincipalDep,
    offset: Annotated[int, Query(ge=0, le=2**62)] = 0,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
) -> dict[str, Any]:
    """A page of the map's sessions by id, with their cameras, counts and alignment."""
    access.authorize(who, map_id=map_id, action="read")
    return maps.session_page(services, map_id=map_id, offset=offset, limit=limit)


@router.get("/v1/sessions/{session_id}", response_model=SessionOut, summary="Read a session", responses=errors(404))
def get_session(session_id: int, services: ServicesDep, who: PrincipalDep) -> dict[str, Any]:
    """The session with its camera, counts, next frame index and alignment."""
    access.authorize(who, map_id=access.map_of_session(services, session_id=session_id), action="read")
    return maps.get_session(services, session_id=session_id)


@router.post(
    "/v1/sessions/{session_id}/frames",
    response_model=IngestResponse,
    summary="Upload a batch of frames",
    responses=errors(
        404,
        (409, "the first index is not the session's next, the session is closed, or the Idempotency-Key is in flight"),
        413,
    ),
)
def upload_frames(
    session_id: int,
    services: ServicesDep,
    who: PrincipalDep,
    images: Annotated[list[UploadFile], File(description="PNG or JPEG frames, in order.")],
    meta: Annotated[str, Form(description='JSON {"frames": [{"index": int, "timestamp": float}, ...]}')],
    idempotency_key: Annotated[str | None, Header(max_length=255)] = None,
) -> Response:
    """VO, keyframe selection and embedding of the batch, stored in one transaction; a replay with
    the same Idempotency-Key gets the stored answer."""
    access.authorize(who, map_id=access.map_of_session(services, session_id=session_id), action="write")
    uploads = [ingest.Upload(filename=f.filename or f"image{k}", data=f.file.read()) for k, f in enumerate(images)]
    code, body = ingest.ingest_frames(
        services, session_id=session_id, uploads=uploads, meta=meta, idempotency_key=idempotency_key
    )
    return JSONResponse(status_code=code, content=body)


@router.get(
    "/v1/sessions/{session_id}/trajectory",
    response_model=TrajectoryOut,
    summary="Read a session's trajectory",
    responses={200: {"content": {"text/plain": {}}, "description": "KITTI or TUM text, or JSON"}, **errors(404)},
)
def get_trajectory(
    session_id: int, services: ServicesDep, who: PrincipalDep, format: Literal["kitti", "tum", "json"] = "json"
) -> Response:
    """Every frame's pose in the map frame (the session's own while it is unaligned)."""
    access.authorize(who, map_id=access.map_of_session(services, session_id=session_id), action="read")
    out = maps.trajectory(services, session_id=session_id, fmt=format)
    if isinstance(out, dict):
        return JSONResponse(out)
    return PlainTextResponse(out, media_type="text/plain")
