"""FastAPI dependencies: the ``Annotated`` aliases every router uses.

``Access`` is the one dependency that every ``/v1`` route goes through: it reads the bearer
key and resolves it to a ``Principal`` (``app.services.access``), or answers 401. Routes that
act on a map ask ``access.authorize`` whether the principal may (``PrincipalDep`` hands them the
same principal: FastAPI runs the dependency once per request).
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from app.services import access
from app.services.container import Services
from app.services.relocalize import KeyframePoseCache, RelocHeads


def get_services(request: Request) -> Services:
    services: Services = request.app.state.services
    return services


def get_pose_cache(request: Request) -> KeyframePoseCache:
    cache: KeyframePoseCache = request.app.state.pose_cache
    return cache


def get_heads(request: Request) -> RelocHeads:
    heads: RelocHeads = request.app.state.heads
    return heads


_bearer = HTTPBearer(
    auto_error=False, description="An API key from `atdn keys create`: `Authorization: Bearer atdn_...`"
)


def require_access(
    request: Request, credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]
) -> access.Principal:
    """Who is asking (401 without a valid key); every request is an admin with auth off."""
    services = get_services(request)
    if not services.settings.auth:
        return access.OPEN
    return access.authenticate(services, token=None if credentials is None else credentials.credentials)


ServicesDep = Annotated[Services, Depends(get_services)]
PoseCacheDep = Annotated[KeyframePoseCache, Depends(get_pose_cache)]
HeadsDep = Annotated[RelocHeads, Depends(get_heads)]
PrincipalDep = Annotated[access.Principal, Depends(require_access)]
Access = Depends(require_access)
