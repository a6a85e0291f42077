"""The operator console (/ui) in a real headless browser: Debian's Chromium driven by Playwright against a
real server with a ready street map and no network beyond loopback. The page loads from the package (no
CDN), lists the map, draws its trajectory, shows a panorama, relocalizes a rendered query (localized, the
estimate drawn) with a prior clicked on the map, and shows the answer; screenshots are checked for content.
Skipped where /usr/bin/chromium is absent (`apt-get install -y chromium`, see the README)."""

from __future__ import annotations

import base64
import json
import os
from pathlib import Path

import numpy as np
import pytest
from service_server import OPERATOR_KEY

CHROMIUM = Path("/usr/bin/chromium")
SCREENSHOTS = (
    Path(os.environ.get("LIDAR_RELOC_CONSOLE_SCREENSHOTS", ""))
    if os.environ.get("LIDAR_RELOC_CONSOLE_SCREENSHOTS")
    else None
)

pytestmark = pytest.mark.skipif(
    not CHROMIUM.is_file(), reason=f"{CHROMIUM} is absent (apt-get install -y chromium)"
)

# The flags a sandboxed machine needs: no background connections to the (closed) network, no GPU.
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


@pytest.fixture(scope="module")
def browser():
    sync_api = pytest.importorskip("playwright.sync_api")
    with sync_api.sync_playwright() as playwright:
        instance = playwright.chromium.launch(
            executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS
        )
        yield instance
        instance.close()


def canvas_pixels(page, selector: str) -> np.ndarray:
    """The canvas's RGBA pixels as the page drew them."""
    data = page.evaluate(f"""() => {{ const c = document.querySelector('{selector}');
        return Array.from(c.getContext('2d').getImageData(0, 0, c.width, c.height).data); }}""")
    width, height = page.evaluate(
        f"() => [document.querySelector('{selector}').width, document.querySelector('{selector}').height]"
    )
    return np.asarray(data, np.uint8).reshape(height, width, 4)


def screenshot(page, tmp_path: Path, name: str) -> np.ndarray:
    import cv2

    path = (SCREENSHOTS or tmp_path) / name
    path.parent.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(path), full_page=True)
    image = cv2.imread(str(path))
    assert image is not None and image.shape[0] > 300 and image.shape[1] > 800
    return image


def test_console_lists_draws_and_relocalizes(served, queries, browser, tmp_path):
    import cv2

    server, seed = served
    png, truth = queries[1]
    query_path = tmp_path / "query.png"
    query_path.write_bytes(png)
    requests_outside = []
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    page.on(
        "request",
        lambda r: (
            None if r.url.startswith((server.url, "blob:", "data:")) else requests_outside.append(r.url)
        ),
    )  # blob: the panorama and the query shown from memory
    page.goto(f"{server.url}/ui")
    assert page.title() == "lidar-reloc console"
    page.fill("#key", OPERATOR_KEY)
    page.click("#save-key")
    row = page.locator(f"tr.map-row[data-map-id='{seed.map_id}']")
    row.wait_for(timeout=15000)
    assert "ready" in row.inner_text() and "15" in row.inner_text()
    page.wait_for_function("document.getElementById('health').textContent === 'ready'", timeout=15000)
    row.click()
    page.wait_for_function("document.getElementById('map-canvas').dataset.panoramas === '15'", timeout=15000)
    assert "15 panoramas" in page.inner_text("#map-title")
    pixels = canvas_pixels(page, "#map-canvas")
    drawn = (pixels[..., 3] > 0) & (pixels[..., :3].max(axis=2) < 200)
    assert drawn.sum() > 200, "the trajectory was not drawn"
    trajectory = screenshot(page, tmp_path, "console_map.png")

    # Thumbnails of the panoramas (every one of 15: at most 12 shown, so every 2nd), fetched with the key.
    page.wait_for_function(
        "document.querySelectorAll('#thumbnails img').length === 8 && "
        "[...document.querySelectorAll('#thumbnails img')].every((i) => i.naturalWidth > 0)",
        timeout=15000,
    )
    # The covered area is shaded: pixels tinted blue-grey beyond the trajectory line.
    tinted = (pixels[..., 2] > pixels[..., 0] + 5) & (pixels[..., 3] > 0)
    assert tinted.mean() > 0.2, "coverage not shaded"
    # A dropped image becomes the query (drag and drop onto the drop zone).
    page.evaluate(
        "(data) => { const bytes = Uint8Array.from(atob(data), (c) => c.charCodeAt(0));\n"
        "        const transfer = new DataTransfer(); "
        "transfer.items.add(new File([bytes], 'dropped.png', {type: 'image/png'}));\n"
        "        document.getElementById('drop-zone').dispatchEvent("
        "new DragEvent('drop', {dataTransfer: transfer})); }",
        base64.b64encode(png).decode(),
    )
    assert page.evaluate("document.getElementById('query-file').files[0].name") == "dropped.png"
    page.wait_for_function("document.getElementById('query-preview').naturalWidth > 0", timeout=15000)

    # Click the first panorama's dot: its image is fetched with the key and shown.
    first = page.evaluate("""() => state.view.toPixel(...state.panoramas.panoramas[0].top_view)""")
    box = page.locator("#map-canvas").bounding_box()
    scale = box["width"] / 900
    page.mouse.click(box["x"] + first[0] * scale, box["y"] + first[1] * scale)
    page.wait_for_function("document.getElementById('panorama-img').naturalWidth > 0", timeout=15000)
    assert page.evaluate("document.getElementById('panorama-img').naturalWidth") == 4 * 320

    # A prior clicked at the query's place, the query camera, the image: localized, and drawn.
    page.check("#use-prior")
    where = page.evaluate(f"""() => state.view.toPixel(...topOf({json.dumps(truth[:3, 3].tolist())}))""")
    page.mouse.click(box["x"] + where[0] * scale, box["y"] + where[1] * scale)
    prior = page.evaluate("state.prior.position")
    assert np.linalg.norm(np.asarray(prior)[:2] - truth[:2, 3]) < 1.0  # the click lands where it was aimed
    page.select_option("#camera-preset", "custom")
    from service_street import QUERY_CAMERA

    camera = {
        "width": QUERY_CAMERA.width,
        "height": QUERY_CAMERA.height,
        "fx": QUERY_CAMERA.fx,
        "fy": QUERY_CAMERA.fy,
        "cx": QUERY_CAMERA.cx,
        "cy": QUERY_CAMERA.cy,
    }
    page.fill("#camera-json", json.dumps(camera))
    page.set_input_files("#query-file", str(query_path))
    page.click("#relocalize")
    page.wait_for_function(
        "document.getElementById('result-status').textContent.startsWith('localized')", timeout=60000
    )
    answer = json.loads(page.inner_text("#result-json"))
    assert answer["mode"] == "global" and answer["inliers"] >= 50
    assert np.linalg.norm(np.asarray(answer["position"]) - truth[:3, 3]) < 0.1
    assert "localized" in page.inner_text("#recent")
    after = canvas_pixels(page, "#map-canvas")
    red = (after[..., 0] > 180) & (after[..., 1] < 90) & (after[..., 2] < 90)
    blue = (after[..., 2] > 150) & (after[..., 0] < 60)
    assert red.sum() > 20 and blue.sum() > 20, "estimate (red) or prior (blue) not drawn"
    # The matches: the query over the panorama window, the PnP inliers in green.
    page.wait_for_function(
        "Number(document.getElementById('matches-canvas').dataset.inliers) > 0", timeout=15000
    )
    inliers = int(page.evaluate("document.getElementById('matches-canvas').dataset.inliers"))
    assert 0 < inliers <= answer["inliers"] * 2
    matches = canvas_pixels(page, "#matches-canvas")
    green = (matches[..., 1] > 100) & (matches[..., 0] < 80) & (matches[..., 2] < 80)
    assert matches.shape[0] > 300 and green.sum() > 100, "no inlier lines drawn"
    assert f"{inliers} PnP inliers" in page.inner_text("#matches-label")
    final = screenshot(page, tmp_path, "console_relocalized.png")
    # The screenshots differ where the answer, the estimate and the panorama appeared.
    assert final.shape[0] >= trajectory.shape[0]
    assert cv2.absdiff(final[: trajectory.shape[0]], trajectory).mean() > 1.0
    assert not requests_outside, requests_outside  # everything came from the service itself
    page.close()
