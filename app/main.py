"""The FastAPI application: ``create_app`` builds it, with its services, from one Settings."""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI

from app import __version__
from app.api.errors import install_error_handlers
from app.api.limits import BodySizeLimit
from app.api.observability import RequestMetrics, RequestObserver
from app.api.routes import bundles, health, keyframes, maps, sessions, viewer
from app.api.routes import metrics as metrics_route
from app.core.config import Settings, get_settings
from app.services.container import Services, build_services
from app.services.pipeline import Pipeline
from app.services.relocalize import KeyframePoseCache, RelocHeads
from app.services.replicas import ReplicaSync

log = logging.getLogger("atdn")


def create_app(settings: Settings | None = None, *, pipeline: Pipeline | None = None) -> FastAPI:
    """The service. Migrations run and models load at start-up (the lifespan), not at import."""
    settings = settings or get_settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        services: Services = build_services(settings, pipeline)
        app.state.services = services
        metrics.attach(services)
        app.state.pose_cache = KeyframePoseCache()
        app.state.heads = RelocHeads(settings.data_dir / "heads")
        # other processes' commits to the maps this one serves (several replicas, one database)
        replicas = ReplicaSync(services, pose_cache=app.state.pose_cache, heads=app.state.heads)
        replicas.start()
        builder = None
        if settings.worker:
            from app.services.mapbuilder import MapBuilder

            builder = MapBuilder(services)
            builder.start()
        app.state.builder = builder
        if not settings.auth:
            log.warning("API keys are OFF (--insecure-dev / ATDN_AUTH=off): anyone who reaches the port is an admin")
        log.info(
            "atdn up: %s, models %s, map-building worker %s",
            services.database_kind,
            services.pipeline.versions(),
            "in-process" if builder else "off (run `atdn worker`)",
        )
        try:
            yield
        finally:
            replicas.stop()
            if builder is not None:
                builder.stop()
            services.close()

    app = FastAPI(
        title="atdn",
        summary="Keyframe map database for visual SLAM (ATDN vSLAM).",
        version=__version__,
        lifespan=lifespan,
    )
    install_error_handlers(app)
    metrics = RequestMetrics()
    app.state.metrics = metrics
    app.add_middleware(BodySizeLimit, max_bytes=settings.max_upload_bytes)
    app.add_middleware(RequestObserver, metrics=metrics)  # outermost: it sees every answer, 413s too
    # each route documents the errors it can give (app/api/responses.py)
    for module in (health, maps, sessions, keyframes, bundles):
        app.include_router(module.router)
    app.include_router(metrics_route.router)
    app.include_router(viewer.router)
    return app
