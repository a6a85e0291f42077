"""FastAPI dependencies of the routes: the running Service and the bearer scheme.

Why: a route declares what it needs in its signature (``service: ServiceDep``) instead of digging it out of
the request.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request
from fastapi.security import HTTPBearer

from app.api.service import Service

# Declares the bearer scheme in the OpenAPI document; the AuthMiddleware does the checking (before the body).
bearer = HTTPBearer(auto_error=False, description="API key: Authorization: Bearer <key>")


async def get_service(request: Request) -> Service:
    """The app's Service (async: FastAPI calls it on the event loop, not through a worker thread)."""
    return request.app.state.service


ServiceDep = Annotated[Service, Depends(get_service)]
