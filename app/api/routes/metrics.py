"""Prometheus metrics of this process (admin key when API keys are on)."""

from __future__ import annotations

from fastapi import APIRouter, Request, Response
from prometheus_client import CONTENT_TYPE_LATEST

from app.api.deps import PrincipalDep
from app.api.responses import errors
from app.services import access

router = APIRouter(tags=["operations"])


@router.get(
    "/metrics",
    response_class=Response,
    summary="Prometheus metrics",
    responses={200: {"content": {"text/plain": {}}}, **errors(401, 403)},
)
def metrics(request: Request, who: PrincipalDep) -> Response:
    """Requests by route and status, latency histograms, frames and keyframes ingested,
    relocalizations by outcome, per-stage timings, index sizes and the worker's lag."""
    access.authorize(who, map_id=None, action="admin")
    return Response(request.app.state.metrics.render(), media_type=CONTENT_TYPE_LATEST)
