"""Map download (KITTI, TUM, JSON, a COLMAP model or the offline bundle) and bundle upload."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, File, Form, Request, Response, UploadFile, status
from fastapi.responses import StreamingResponse

from app.api.deps import Access, PrincipalDep, ServicesDep
from app.api.responses import created, errors, set_location
from app.schemas import MapOut
from app.services import access, bundles

router = APIRouter(prefix="/v1/maps", tags=["maps"], dependencies=[Access], responses=errors(401, 422))

_MEDIA = {"kitti": "text/plain", "tum": "text/plain", "json": "application/json"}


@router.get(
    "/{map_id}/export",
    response_class=Response,
    summary="Download a map",
    responses={
        200: {"content": {"application/zip": {}, "text/plain": {}, "application/json": {}}},
        **errors(404, (409, "format=bundle of a map whose keyframes have several encoder versions")),
    },
)
def export_map(
    map_id: int,
    services: ServicesDep,
    who: PrincipalDep,
    format: Literal["bundle", "kitti", "tum", "json", "colmap"] = "bundle",
) -> Response:
    """Download the map: its keyframe poses as text/JSON, a COLMAP text model with the keyframe
    images (zip), or the whole map as a bundle (zip)."""
    access.authorize(who, map_id=map_id, action="read")
    if format in ("bundle", "colmap"):
        export = bundles.export_bundle if format == "bundle" else bundles.export_colmap
        fh, name = export(services, map_id=map_id)

        def chunks() -> Any:
            with fh:
                while block := fh.read(1 << 20):
                    yield block

        return StreamingResponse(
            chunks(), media_type="application/zip", headers={"Content-Disposition": f'attachment; filename="{name}"'}
        )
    body, name = bundles.export_text(services, map_id=map_id, fmt=format)
    return Response(body, media_type=_MEDIA[format], headers={"Content-Disposition": f'attachment; filename="{name}"'})


@router.post(
    "/import",
    status_code=status.HTTP_201_CREATED,
    response_model=MapOut,
    summary="Upload a map bundle",
    responses={
        **created("map"),
        **errors(
            403,
            (404, "no map merge_into"),
            (409, "merge_into a map that shares no verified overlap with the bundle (nothing stored)"),
            413,
        ),
    },
)
def import_map(
    services: ServicesDep,
    who: PrincipalDep,
    bundle: Annotated[UploadFile, File(description="A map bundle from GET /v1/maps/{id}/export?format=bundle.")],
    request: Request,
    response: Response,
    name: Annotated[
        str | None, Form(max_length=200, description="Name of the new map (default: the bundle's).")
    ] = None,
    merge_into: Annotated[
        int | None,
        Form(
            description="Merge the bundle into this map instead of keeping it as a new one (409, and nothing "
            "stored, when the two share no verified overlap)."
        ),
    ] = None,
) -> dict[str, Any]:
    """A new map from a bundle (or the bundle merged into a map). Admin keys only."""
    access.authorize(who, map_id=merge_into, action="admin")
    made = bundles.import_bundle(
        services,
        bundle=bundle.file,
        name=name,
        max_bytes=services.settings.max_upload_bytes * 4,
        merge_into=merge_into,
        builder=request.app.state.builder,
    )
    set_location(request, response, "get_map", map_id=made["id"])
    return made
