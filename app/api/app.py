"""The FastAPI application factory (``uvicorn --factory app.api.app:create_app`` works too)."""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI
from starlette.concurrency import run_in_threadpool

from app.api.auth import AuthMiddleware
from app.api.console import install_console
from app.api.docs import install_docs
from app.api.errors import install_error_handlers
from app.api.limits import BodySizeLimit, UploadSlots, route_body_limits
from app.api.metrics import MetricsMiddleware
from app.api.routes import probes, router
from app.api.service import Service
from app.settings import Settings, load_settings

log = logging.getLogger(__name__)

API_VERSION = "1.0.0"
DESCRIPTION = (
    "Camera relocalization in prior LiDAR maps. Operators upload maps (cloud + trajectory) which are built "
    "into map databases by background jobs; robots POST a query image with its intrinsics and get the camera "
    "pose in the map frame. Errors are JSON {code, message}. Auth: Authorization: Bearer <key> (roles "
    "operator, robot); /healthz, /readyz and /metrics are open."
)


def create_app(settings: Settings | None = None, preload_maps: bool = False) -> FastAPI:
    """The service app; nothing touches the disk until the lifespan starts."""
    settings = settings or load_settings()
    service = Service(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:  # noqa: ARG001  FastAPI's lifespan signature
        await run_in_threadpool(service.start)
        if preload_maps:
            await run_in_threadpool(service.preload)
        try:
            yield
        finally:
            await run_in_threadpool(service.stop)

    app = FastAPI(
        title="lidar-reloc",
        version=API_VERSION,
        description=DESCRIPTION,
        lifespan=lifespan,
        docs_url=None,  # /docs and /redoc from the package's assets, not a CDN (app/api/docs.py)
        redoc_url=None,
    )
    app.state.service = service
    install_docs(app)
    install_console(app)
    install_error_handlers(app)
    app.include_router(router)
    app.include_router(probes)
    # add_middleware wraps: the last added is the outermost, so the order is
    # metrics -> auth (before the body is read) -> upload slots -> body size cap -> FastAPI.
    app.add_middleware(
        BodySizeLimit,
        limit_for=route_body_limits(
            settings.max_image_bytes,
            settings.max_cloud_bytes,
            settings.max_trajectory_bytes,
            settings.max_adaptation_bytes,
        ),
    )
    app.add_middleware(
        UploadSlots, max_uploads=settings.max_concurrent_uploads, retry_after_s=settings.retry_after_s
    )
    app.add_middleware(AuthMiddleware, keys=service.keys)
    app.add_middleware(MetricsMiddleware, metrics=service.metrics)
    return app
