from fastapi import APIRouter, Response

from app.api.deps import Access, ServicesDep
from app.services import maps

router = APIRouter(prefix="/v1/keyframes", tags=["keyframes"], dependencies=[Access])


@router.get("/{keyframe_id}/image", response_class=Response, responses={200: {"content": {"image/jpeg": {}}}})
def keyframe_image(keyframe_id: int, services: ServicesDep) -> Response:
    """The keyframe's image at the network resolution, as stored (JPEG)."""
    return Response(maps.keyframe_image(services, keyframe_id=keyframe_id), media_type="image/jpeg")
