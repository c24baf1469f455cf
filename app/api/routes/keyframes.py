from fastapi import APIRouter, Response

from app.api.deps import Access, PrincipalDep, ServicesDep
from app.api.responses import errors
from app.services import access, maps

router = APIRouter(prefix="/v1/keyframes", tags=["keyframes"], dependencies=[Access], responses=errors(401, 422))


@router.get(
    "/{keyframe_id}/image",
    response_class=Response,
    summary="Read a keyframe's image",
    responses={200: {"content": {"image/jpeg": {}}}, **errors(404)},
)
def keyframe_image(keyframe_id: int, services: ServicesDep, who: PrincipalDep) -> Response:
    """The keyframe's image at the network resolution, as stored (JPEG)."""
    access.authorize(who, map_id=access.map_of_keyframe(services, keyframe_id=keyframe_id), action="read")
    return Response(maps.keyframe_image(services, keyframe_id=keyframe_id), media_type="image/jpeg")
