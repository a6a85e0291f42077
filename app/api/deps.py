"""FastAPI dependencies of the routes: the running Service (``service: ServiceDep``) and the bearer scheme."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request
from fastapi.security import HTTPBearer

from app.api.service import Service

# Declares the bearer scheme in the OpenAPI document; the AuthMiddleware does the checking (before the body).
bearer = HTTPBearer(auto_error=False, description="API key: Authorization: Bearer <key>")


async def get_service(request: Request) -> Service:
    """The app's Service (async, so FastAPI calls it on the event loop, not a worker thread)."""
    return request.app.state.service


ServiceDep = Annotated[Service, Depends(get_service)]
