"""Map download (KITTI, TUM, JSON or the offline bundle) and bundle upload."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, File, Form, Request, Response, UploadFile, status
from fastapi.responses import StreamingResponse

from app.api.deps import Access, PrincipalDep, ServicesDep
from app.schemas import MapOut
from app.services import access, bundles

router = APIRouter(prefix="/v1/maps", tags=["maps"], dependencies=[Access])

_MEDIA = {"kitti": "text/plain", "tum": "text/plain", "json": "application/json"}


@router.get(
    "/{map_id}/export",
    response_class=Response,
    responses={200: {"content": {"application/zip": {}, "text/plain": {}, "application/json": {}}}},
)
def export_map(
    map_id: int,
    services: ServicesDep,
    who: PrincipalDep,
    format: Literal["bundle", "kitti", "tum", "json"] = "bundle",
) -> Response:
    """Download the map: its keyframe poses as text/JSON, or the whole map as a bundle."""
    access.authorize(who, map_id=map_id, action="read")
    if format == "bundle":
        fh, name = bundles.export_bundle(services, map_id=map_id)

        def chunks() -> Any:
            with fh:
                while block := fh.read(1 << 20):
                    yield block

        return StreamingResponse(
            chunks(), media_type="application/zip", headers={"Content-Disposition": f'attachment; filename="{name}"'}
        )
    body, name = bundles.export_text(services, map_id=map_id, fmt=format)
    return Response(body, media_type=_MEDIA[format], headers={"Content-Disposition": f'attachment; filename="{name}"'})


@router.post("/import", status_code=status.HTTP_201_CREATED, response_model=MapOut)
def import_map(
    services: ServicesDep,
    who: PrincipalDep,
    bundle: Annotated[UploadFile, File(description="A map bundle from GET /v1/maps/{id}/export?format=bundle.")],
    request: Request,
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
    access.authorize(who, map_id=merge_into, action="admin")
    return bundles.import_bundle(
        services,
        bundle=bundle.file,
        name=name,
        max_bytes=services.settings.max_upload_bytes * 4,
        merge_into=merge_into,
        builder=request.app.state.builder,
    )
