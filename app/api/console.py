"""The operator console at /ui: one HTML page from the package (inline script and style; no CDN, no build
step), using the same REST API with a key typed in once (kept in the browser's localStorage)."""

from __future__ import annotations

from importlib.resources import files

from fastapi import FastAPI
from fastapi.responses import HTMLResponse

CONSOLE_URL = "/ui"


def console_html() -> str:
    return (files("app.api") / "console" / "index.html").read_text(encoding="utf-8")


def install_console(app: FastAPI) -> None:
    """GET /ui: the console page (open: app.api.auth.required_role leaves everything outside /v1
    unauthenticated; the page's own API calls carry the key)."""

    @app.get(CONSOLE_URL, include_in_schema=False)
    async def console() -> HTMLResponse:
        return HTMLResponse(console_html())
