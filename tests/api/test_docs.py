"""The interactive API docs against a real server with keys configured: open, served from the package (no
CDN, so they work offline), and counted in /metrics under their own route labels."""

from __future__ import annotations

import json
import re

import httpx
from prometheus_client.parser import text_string_to_metric_families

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


def _requests_by_route(server) -> dict[tuple[str, str], float]:
    """lidar_reloc_http_requests_total of GET requests: (route, status) -> count."""
    text = httpx.get(f"{server.url}/metrics", timeout=30).text
    counts = {}
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            if sample.name == "lidar_reloc_http_requests_total" and sample.labels["method"] == "GET":
                counts[(sample.labels["route"], sample.labels["status"])] = sample.value
    return counts


def test_docs_requests_are_counted_under_their_own_routes(served):
    server, _seed = served
    before = _requests_by_route(server)
    page = httpx.get(f"{server.url}/docs", timeout=30)
    assert page.status_code == 200
    assert httpx.get(f"{server.url}/openapi.json", timeout=30).status_code == 200
    css = next(a for a in _assets(page.text) if a.endswith(".css"))
    assert httpx.get(f"{server.url}{css}", timeout=30).status_code == 200
    assert httpx.get(f"{server.url}/no-such-page", timeout=30).status_code == 404
    after = _requests_by_route(server)
    grown = {key: after[key] - before.get(key, 0.0) for key in after if after[key] != before.get(key, 0.0)}
    assert grown == {
        ("/docs", "200"): 1.0,
        ("/openapi.json", "200"): 1.0,
        ("/docs/static", "200"): 1.0,  # the assets' mount: one label for every file, not one per path
        ("unmatched", "404"): 1.0,  # only the unknown path
        ("/metrics", "200"): 1.0,  # the first scrape
    }
