"""Maps: create, list, read, delete; their keyframes; relocalization against them."""

from __future__ import annotations

import json
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import APIRouter, File, Form, Query, Request, Response, UploadFile, status
from fastapi.responses import JSONResponse

from app.api.deps import Access, HeadsDep, PoseCacheDep, PrincipalDep, ServicesDep
from app.api.responses import created, errors, set_location
from app.core.errors import InvalidInput
from app.schemas import Camera, GraphOut, KeyframeList, MapCreate, MapList, MapOut, MergeRequest, RelocResponse
from app.services import access, maps, merge, relocalize
from models.data.kitti import Intrinsics
from models.views import mount_rotation

router = APIRouter(prefix="/v1/maps", tags=["maps"], dependencies=[Access], responses=errors(401, 422))


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=MapOut,
    summary="Create a map",
    responses={**created("map"), **errors(403, (409, "a map of that name exists"), 413)},
)
def create_map(
    body: MapCreate, services: ServicesDep, who: PrincipalDep, request: Request, response: Response
) -> dict[str, Any]:
    """An empty map; its sessions come next (POST /v1/maps/{id}/sessions). Admin keys only."""
    access.authorize(who, map_id=None, action="admin")
    made = maps.create_map(services, name=body.name, description=body.description)
    set_location(request, response, "get_map", map_id=made["id"])
    return made


@router.get("", response_model=MapList, summary="List maps")
def list_maps(
    services: ServicesDep,
    who: PrincipalDep,
    offset: Annotated[int, Query(ge=0, le=2**62)] = 0,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
) -> dict[str, Any]:
    """A page of maps by id, with their counts (a vehicle key sees its own maps only)."""
    return maps.list_maps(services, offset=offset, limit=limit, only=None if who.is_admin else who.map_ids)


@router.get("/{map_id}", response_model=MapOut, summary="Read a map", responses=errors(404))
def get_map(map_id: int, services: ServicesDep, who: PrincipalDep) -> dict[str, Any]:
    """The map with its counts and the state of its pose graph."""
    access.authorize(who, map_id=map_id, action="read")
    return maps.get_map(services, map_id=map_id)


@router.delete("/{map_id}", status_code=status.HTTP_204_NO_CONTENT, summary="Delete a map", responses=errors(403, 404))
def delete_map(
    map_id: int, services: ServicesDep, who: PrincipalDep, pose_cache: PoseCacheDep, heads: HeadsDep
) -> Response:
    """The map with its sessions, frames, keyframes and index. Admin keys only."""
    access.authorize(who, map_id=map_id, action="admin")
    maps.delete_map(services, map_id=map_id)
    pose_cache.drop(map_id)
    heads.drop(map_id)
    services.lens_views.drop(map_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.get("/{map_id}/graph", response_model=GraphOut, summary="Read a map's pose graph", responses=errors(404))
def get_graph(map_id: int, services: ServicesDep, who: PrincipalDep) -> dict[str, Any]:
    """The pose graph: keyframes (map-frame poses), edges (odometry, loop, inter-session) and components."""
    access.authorize(who, map_id=map_id, action="read")
    return maps.graph(services, map_id=map_id)


@router.post(
    "/{map_id}/merge",
    response_model=MapOut,
    summary="Merge another map into this one",
    responses=errors(403, 404, (409, "the two maps share no verified overlap (nothing changes)"), 413),
)
def merge_map(
    map_id: int, body: MergeRequest, services: ServicesDep, who: PrincipalDep, request: Request
) -> dict[str, Any]:
    """Merge another map into this one. 409 when no verified overlap is found (nothing changes)."""
    access.authorize(who, map_id=map_id, action="admin")
    return merge.merge_maps(services, target_id=map_id, source_id=body.source_map_id, builder=request.app.state.builder)


@router.get("/{map_id}/keyframes", response_model=KeyframeList, summary="List a map's keyframes", responses=errors(404))
def list_keyframes(
    map_id: int,
    services: ServicesDep,
    who: PrincipalDep,
    offset: Annotated[int, Query(ge=0, le=2**62)] = 0,
    limit: Annotated[int, Query(ge=1, le=10_000)] = 100,
) -> dict[str, Any]:
    """A page of the map's keyframes by id, with their map-frame and raw VO poses."""
    access.authorize(who, map_id=map_id, action="read")
    return maps.keyframe_page(services, map_id=map_id, offset=offset, limit=limit)


@router.post(
    "/{map_id}/relocalize",
    response_model=RelocResponse,
    summary="Relocalize an image against the map",
    responses=errors(
        (404, "no such map, or it holds no keyframes yet"),
        (409, "method=tight before the map-building worker trained the map's head (head_not_ready)"),
        413,
    ),
)
def relocalize_image(
    map_id: int,
    services: ServicesDep,
    who: PrincipalDep,
    pose_cache: PoseCacheDep,
    heads: HeadsDep,
    image: Annotated[UploadFile, File(description="The query image, PNG or JPEG.")],
    k: Annotated[int, Form(ge=1, le=relocalize.MAX_K)] = 5,
    method: Annotated[Literal["loose", "tight"], Form()] = "loose",
    camera: Annotated[
        str | None,
        Form(
            description='Optional JSON {"fx","fy","cx","cy","width","height"} of the query camera '
            "(default: the nearest keyframe's session camera), with mount_yaw_deg and mount_pitch_deg "
            "where the camera is turned on its car (neither given: the nearest keyframe's session's turn; "
            "0 declares straight ahead). A mount_height_m in it is accepted and "
            "not needed: the refinement measures the scale under the matched keyframe's camera."
        ),
    ] = None,
) -> Response:
    """Where was this image taken? Stage timings come back in the Server-Timing header."""
    access.authorize(who, map_id=map_id, action="read")
    intr, mount = None, None
    if camera is not None:
        try:
            cam = Camera.model_validate(json.loads(camera))
        except (ValueError, TypeError) as exc:
            raise InvalidInput(f"camera is not valid: {exc}") from None
        intr = Intrinsics(cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height)
        if cam.mount_yaw_deg is not None or cam.mount_pitch_deg is not None:  # declared: straight is a turn too
            turned = mount_rotation(cam.mount_yaw_deg or 0.0, cam.mount_pitch_deg or 0.0)
            mount = np.eye(3) if turned is None else turned
    data = image.file.read()
    body, timings = relocalize.relocalize(
        services,
        map_id=map_id,
        image=data,
        filename=image.filename or "image",
        k=k,
        method=method,
        camera=intr,
        pose_cache=pose_cache,
        heads=heads,
        mount=mount,
    )
    timing = ", ".join(f"{k};dur={v:.2f}" for k, v in timings.items())
    return JSONResponse(RelocResponse.model_validate(body).model_dump(), headers={"Server-Timing": timing})
