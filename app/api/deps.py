"""FastAPI dependencies: the ``Annotated`` aliases every router uses.

``Access`` is the one dependency that every ``/v1`` route goes through; it is where API-key
authentication plugs in (ROADMAP: bearer keys with admin and vehicle roles). Today it admits
every request.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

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


def require_access(request: Request) -> None:
    """Admit the request. The single place where authentication and map scoping will go."""


ServicesDep = Annotated[Services, Depends(get_services)]
PoseCacheDep = Annotated[KeyframePoseCache, Depends(get_pose_cache)]
HeadsDep = Annotated[RelocHeads, Depends(get_heads)]
Access = Depends(require_access)
