"""The interactive API docs against a real server with keys configured: open, and served from the package
(no CDN, so they work offline)."""

from __future__ import annotations

import json
import re

import httpx

ASSET = re.compile(r"""(?:src|href)\s*=\s*["']([^"']+)["']""")


def _assets(html: str) -> list[str]:
    return ASSET.findall(html)


def _only_local(html: str) -> None:
    assert "cdn" not in html.lower()
    assert not re.search(r"https?://|(?:src|href)\s*=\s*[\"']//", html), "a URL on another host"


def test_swagger_ui_is_served_from_the_package_without_a_key(served):
    server, _seed = served
    page = httpx.get(f"{server.url}/docs", timeout=30)  # no Authorization header: the docs stay open
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    _only_local(page.text)
    assets = _assets(page.text)
    js = [a for a in assets if a.endswith(".js")]
    css = [a for a in assets if a.endswith(".css")]
    assert len(js) == 1 and len(css) == 1, assets
    assert all(a.startswith("/") for a in assets), assets
    for url, kind, size in ((js[0], "javascript", 500_000), (css[0], "css", 50_000)):
        asset = httpx.get(f"{server.url}{url}", timeout=30)
        assert asset.status_code == 200, url
        assert kind in asset.headers["content-type"] and len(asset.content) > size, (url, len(asset.content))
    bundle = httpx.get(f"{server.url}{js[0]}", timeout=30).text
    assert "SwaggerUIBundle" in bundle
    # The document is OpenAPI 3.1, which Swagger UI renders from version 5 on (isOAS31); 4 refuses it.
    document = httpx.get(f"{server.url}/openapi.json", timeout=30)
    assert document.status_code == 200 and json.loads(document.text)["openapi"].startswith("3.1")
    assert "isOAS31" in bundle
    redirect = httpx.get(f"{server.url}/docs/oauth2-redirect", timeout=30)
    assert redirect.status_code == 200 and "swaggerUIRedirectOauth2" in redirect.text


def test_redoc_is_served_from_the_package_without_a_key(served):
    server, _seed = served
    page = httpx.get(f"{server.url}/redoc", timeout=30)
    assert page.status_code == 200
    _only_local(page.text)
    (script,) = [a for a in _assets(page.text) if a.endswith(".js")]
    asset = httpx.get(f"{server.url}{script}", timeout=30)
    assert asset.status_code == 200 and len(asset.content) > 500_000 and "Redoc" in asset.text[:2000]
    assert httpx.get(f"{server.url}/docs/static/no-such-file.js", timeout=30).status_code == 404
