"""The operator console at /ui: one self-contained HTML page of the package over the public REST API."""

from __future__ import annotations

from importlib.resources import files

from fastapi import FastAPI
from fastapi.responses import HTMLResponse

CONSOLE_URL = "/ui"


def console_html() -> str:
    return (files("app.api") / "console" / "index.html").read_text(encoding="utf-8")


def install_console(app: FastAPI) -> None:
    """GET /ui, open like everything outside /v1 (the page's API calls carry the key)."""

    @app.get(CONSOLE_URL, include_in_schema=False)
    async def console() -> HTMLResponse:
        return HTMLResponse(console_html())
