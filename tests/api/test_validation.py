"""Every bad request gets its 4xx with a JSON {code, message}, and leaves the database, the files and the
other maps exactly as they were. Runs against a real server (uvicorn subprocess) with small limits."""

from __future__ import annotations

import json
import math
import struct
import zlib

import httpx
import numpy as np
import pytest
from conftest import copy_data_dir, replace_file
from service_server import OPERATOR_KEY, ROBOT_KEY, ServerProcess, service_env

from app.client import LidarRelocClient, ServiceError, encode_png

MAX_IMAGE_BYTES = 1_000_000
MAX_IMAGE_PIXELS = 2_000_000
MAX_CLOUD_BYTES = 1_000_000
CAMERA = {"width": 640, "height": 360, "fx": 420.0, "fy": 420.0, "cx": 320.0, "cy": 180.0}
DEEP_JSON = "[" * 1000 + "]" * 1000  # 2 KB that json.loads cannot decode (RecursionError)
FACE_FOCAL = 2 * 320 / math.pi  # the street map's HEC faces (face_px 320): the query is resized by this / fy


@pytest.fixture(scope="module")
def served(seed_map, tmp_path_factory):
    data_dir = copy_data_dir(seed_map, tmp_path_factory.mktemp("validation"))
    env = service_env(
        max_image_bytes=MAX_IMAGE_BYTES, max_image_pixels=MAX_IMAGE_PIXELS, max_cloud_bytes=MAX_CLOUD_BYTES
    )
    server = ServerProcess(data_dir, env).start()
    yield server, seed_map
    server.stop()


@pytest.fixture(scope="module")
def query_png(queries) -> bytes:
    return queries[1][0]


@pytest.fixture(scope="module")
def before(served, query_png):
    """What the service holds and answers before any bad request (compared at the end)."""
    server, seed = served
    with LidarRelocClient(server.url, ROBOT_KEY) as client:
        maps = [(m.id, m.status, m.n_points, m.n_panoramas) for m in client.list_maps()]
        result = client.relocalize(seed.map_id, query_png, CAMERA)
    assert result.status == "localized"
    return maps, result


# Every test here runs after `before` recorded what the service answers (the last test compares).
pytestmark = pytest.mark.usefixtures("before")


def _post(server, path: str, key: str | None = ROBOT_KEY, **kwargs) -> httpx.Response:
    headers = {"Authorization": f"Bearer {key}"} if key else {}
    return httpx.post(f"{server.url}{path}", headers=headers, timeout=60, **kwargs)


def _assert_error(response: httpx.Response, status: int, code: str, *words: str) -> None:
    assert response.status_code == status, response.text
    body = response.json()
    assert set(body) == {"code", "message"}
    assert body["code"] == code, body
    for word in words:
        assert word in body["message"], body


def _png_header_only(width: int, height: int) -> bytes:
    """A PNG whose header claims width x height but that holds almost no data (a decompression bomb's
    shape)."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(b"\0" * 64))
        + chunk(b"IEND", b"")
    )


# --- auth --------------------------------------------------------------------------------------------------
def test_auth_missing_wrong_and_insufficient_keys(served, street_files):
    server, seed = served
    no_key = httpx.get(f"{server.url}/v1/maps")
    _assert_error(no_key, 401, "unauthorized", "Bearer")
    assert no_key.headers["www-authenticate"] == "Bearer"
    _assert_error(
        httpx.get(f"{server.url}/v1/maps", headers={"Authorization": "Bearer not-a-key"}), 401, "unauthorized"
    )
    _assert_error(
        httpx.get(f"{server.url}/v1/maps", headers={"Authorization": f"Basic {ROBOT_KEY}"}),
        401,
        "unauthorized",
    )
    files = {
        "cloud": ("c.pcd", street_files[0].read_bytes()),
        "trajectory": ("t.tum", street_files[1].read_bytes()),
    }
    _assert_error(
        _post(server, "/v1/maps", ROBOT_KEY, files=files, data={"name": "x"}), 403, "forbidden", "operator"
    )
    robot_delete = httpx.delete(
        f"{server.url}/v1/maps/{seed.map_id}", headers={"Authorization": f"Bearer {ROBOT_KEY}"}
    )
    _assert_error(robot_delete, 403, "forbidden")
    _assert_error(_post(server, f"/v1/maps/{seed.map_id}/relocalize", None), 401, "unauthorized")
    # Read routes take either role; the probes take none.
    for key in (ROBOT_KEY, OPERATOR_KEY):
        assert (
            httpx.get(
                f"{server.url}/v1/maps/{seed.map_id}", headers={"Authorization": f"Bearer {key}"}
            ).status_code
            == 200
        )
    for path in ("/healthz", "/readyz", "/metrics"):
        assert httpx.get(f"{server.url}{path}").status_code == 200


def test_operator_key_may_relocalize(served, query_png):
    server, seed = served
    with LidarRelocClient(server.url, OPERATOR_KEY) as client:
        assert client.relocalize(seed.map_id, query_png, CAMERA).status == "localized"


# --- relocalize inputs -------------------------------------------------------------------------------------
def test_image_limits_answer_413(served):
    server, seed = served
    path = f"/v1/maps/{seed.map_id}/relocalize"
    big = np.random.default_rng(0).integers(0, 256, size=(900, 900), dtype=np.uint8)  # noise: PNG ~ 0.8 MB+
    big_png = encode_png(np.tile(big, (1, 2)))
    assert len(big_png) > MAX_IMAGE_BYTES
    over = _post(server, path, files={"image": ("q.png", big_png)}, data={"camera": json.dumps(CAMERA)})
    _assert_error(over, 413, "payload_too_large", "bytes")
    bomb = _png_header_only(3000, 3000)  # 9 MP claimed, ~100 bytes sent
    camera = {**CAMERA, "width": 3000, "height": 3000, "cx": 1500.0, "cy": 1500.0}
    _assert_error(
        _post(server, path, files={"image": ("q.png", bomb)}, data={"camera": json.dumps(camera)}),
        413,
        "payload_too_large",
        "pixels",
    )
    way_over = b"\0" * (MAX_IMAGE_BYTES + (2 << 20))  # beyond the whole-body cap: refused before parsing
    _assert_error(
        _post(server, path, files={"image": ("q.png", way_over)}, data={"camera": json.dumps(CAMERA)}),
        413,
        "payload_too_large",
    )


@pytest.mark.parametrize(
    ("image", "camera", "code", "words"),
    [
        (b"definitely not an image", CAMERA, "invalid_image", ["PNG or JPEG"]),
        (b"GIF89a" + b"\0" * 64, CAMERA, "invalid_image", []),
        ("truncated", CAMERA, "invalid_image", ["corrupt"]),
        ("query", None, "invalid_request", ["camera"]),
        ("query", "{not json", "invalid_request", ["camera", "JSON"]),
        ("query", {**CAMERA, "fx": float("nan")}, "invalid_camera", ["camera.fx"]),
        ("query", {**CAMERA, "fy": float("inf")}, "invalid_camera", ["camera.fy"]),
        ("query", {**CAMERA, "fx": -420.0}, "invalid_camera", ["camera.fx"]),
        ("query", {**CAMERA, "width": 0}, "invalid_camera", ["camera.width"]),
        ("query", {**CAMERA, "width": 641}, "invalid_camera", ["641x360", "640x360"]),
        ("query", {**CAMERA, "cx": 900.0}, "invalid_camera", ["principal point"]),
        ("query", {**CAMERA, "distortion": [0.1, 0.0, 0.0]}, "invalid_camera", ["distortion"]),
        ("query", {**CAMERA, "focal": 1.0}, "invalid_camera", ["focal"]),
        # Numbers only: a string or a boolean is refused; an integer is a number (refused here for cx alone).
        ("query", {**CAMERA, "fx": "707.0912"}, "invalid_camera", ["camera.fx", "number"]),
        ("query", {**CAMERA, "fy": True}, "invalid_camera", ["camera.fy"]),
        ("query", {**CAMERA, "width": "640"}, "invalid_camera", ["camera.width", "integer"]),
        ("query", {**CAMERA, "distortion": [0.1, "0", 0.0, 0.0]}, "invalid_camera", ["camera.distortion.1"]),
        ("query", {**CAMERA, "fx": 420, "fy": 420, "cx": 900}, "invalid_camera", ["principal point"]),
        # The working image (the query resized by FACE_FOCAL / fy) is bounded by max_image_pixels too.
        ("query", {**CAMERA, "fx": 1e-300, "fy": 1e-300}, "invalid_camera", ["fy=1e-300", "working image"]),
        (
            "query",
            {**CAMERA, "fx": 30.0, "fy": 30.0},
            "invalid_camera",
            [
                "fy=30 ",
                f"{round(640 * FACE_FOCAL / 30)}x{round(360 * FACE_FOCAL / 30)} working image",
                f"limit of {MAX_IMAGE_PIXELS} pixels",
            ],
        ),
    ],
)
def test_bad_image_or_camera_answers_422(served, query_png, image, camera, code, words):
    server, seed = served
    payload = {"query": query_png, "truncated": query_png[: len(query_png) // 3]}.get(image, image)
    data = {} if camera is None else {"camera": camera if isinstance(camera, str) else json.dumps(camera)}
    response = _post(
        server, f"/v1/maps/{seed.map_id}/relocalize", files={"image": ("q.png", payload)}, data=data
    )
    _assert_error(response, 422, code, *words)


@pytest.mark.parametrize(
    ("width", "height", "fill"), [(16, 16, "noise"), (1600, 6, "noise"), (640, 360, "black")]
)
def test_degenerate_images_get_an_answer_not_a_500(served, width, height, fill):
    server, seed = served
    rng = np.random.default_rng(1)
    pixels = (
        rng.integers(0, 256, (height, width), dtype=np.uint8)
        if fill == "noise"
        else np.zeros((height, width), np.uint8)
    )
    camera = {"width": width, "height": height, "fx": 400.0, "fy": 400.0, "cx": width / 2, "cy": height / 2}
    response = _post(
        server,
        f"/v1/maps/{seed.map_id}/relocalize",
        files={"image": ("q.png", encode_png(pixels))},
        data={"camera": json.dumps(camera)},
    )
    assert response.status_code in (200, 422), response.text
    if response.status_code == 200:
        assert response.json()["status"] == "not_localized" and response.json()["reason"]
    else:
        assert response.json()["code"] in ("invalid_image", "invalid_camera")


@pytest.mark.parametrize(
    ("field", "value", "words"),
    [
        ("prior", {"position": [1.0, 2.0], "radius_m": 5.0}, ["prior.position"]),
        ("prior", {"position": [1.0, 2.0, 0.0], "radius_m": -5.0}, ["prior.radius_m"]),
        ("prior", {"position": [1.0, 2.0, 0.0], "radius_m": 5.0, "heading_tolerance_deg": 500}, ["heading"]),
        ("prior", {"radius_m": 5.0}, ["position is required without pose"]),
        (
            "prior",
            {"pose": [[2.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], "radius_m": 3.0},
            ["pose", "rotation"],
        ),
        ("prior", {"pose": [[1.0, 0, 0], [0, 1, 0], [0, 0, 1]], "radius_m": 3.0}, ["pose", "4x4"]),
        (
            "prior",
            {"pose": [[1.0, 0, 0, 0], [0, 1, 0], [0, 0, 1, 0], [0, 0, 0, 1]], "radius_m": 3.0},
            ["pose"],
        ),
        (
            "prior",
            {"pose": [[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]], "radius_m": 3.0},
            ["last row"],
        ),
        (
            "prior",
            {
                "pose": [[1.0, 0, 0, 5], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]],
                "position": [0, 0, 0],
                "radius_m": 3.0,
            },
            ["disagree"],
        ),
        ("options", {"top_k": 0}, ["options.top_k"]),
        ("options", {"top_k_prime": "many"}, ["options.top_k_prime"]),
        ("options", {"speed": "fast"}, ["speed"]),
    ],
)
def test_bad_prior_or_options_answer_422(served, query_png, field, value, words):
    server, seed = served
    data = {"camera": json.dumps(CAMERA), field: json.dumps(value)}
    response = _post(
        server, f"/v1/maps/{seed.map_id}/relocalize", files={"image": ("q.png", query_png)}, data=data
    )
    _assert_error(response, 422, "invalid_request", *words)


def test_largest_working_image_within_the_pixel_limit_is_served(served, query_png):
    """The working-size bound refuses no more than it must: a focal length whose working image is just
    under max_image_pixels gets an answer (a 200, localized or not)."""
    server, seed = served
    fy = FACE_FOCAL * math.sqrt(640 * 360 / (MAX_IMAGE_PIXELS * 0.9))  # a working image of 0.9 x the limit
    camera = {**CAMERA, "fx": fy, "fy": fy}
    data = {"camera": json.dumps(camera), "options": json.dumps({"top_k_prime": 1})}
    response = _post(
        server, f"/v1/maps/{seed.map_id}/relocalize", files={"image": ("q.png", query_png)}, data=data
    )
    assert response.status_code == 200, response.text


@pytest.mark.parametrize("part", ["camera", "prior", "options"])
def test_deeply_nested_json_parts_answer_422(served, query_png, part):
    server, seed = served
    path, files = f"/v1/maps/{seed.map_id}/relocalize", {"image": ("q.png", query_png)}
    for value, words in (
        (DEEP_JSON, f"{part}: JSON nested deeper than"),  # beyond what json.loads can decode
        ('{"position": ' + "[" * 20 + "]" * 20 + "}", f"{part}: JSON nested deeper than 16 levels"),
    ):
        data = {"camera": json.dumps(CAMERA), part: value}
        _assert_error(_post(server, path, files=files, data=data), 422, "invalid_request", words)


def test_unknown_ids_answer_404(served, query_png):
    server, seed = served
    headers = {"Authorization": f"Bearer {OPERATOR_KEY}"}
    files, data = {"image": ("q.png", query_png)}, {"camera": json.dumps(CAMERA)}
    _assert_error(
        _post(server, "/v1/maps/nope/relocalize", files=files, data=data), 404, "map_not_found", "nope"
    )
    _assert_error(httpx.get(f"{server.url}/v1/maps/nope", headers=headers), 404, "map_not_found")
    _assert_error(httpx.delete(f"{server.url}/v1/maps/nope", headers=headers), 404, "map_not_found")
    _assert_error(
        httpx.get(f"{server.url}/v1/maps/nope/panoramas/0.png", headers=headers), 404, "map_not_found"
    )
    _assert_error(httpx.get(f"{server.url}/v1/jobs/nope", headers=headers), 404, "job_not_found")
    n = seed.info.n_panoramas
    _assert_error(
        httpx.get(f"{server.url}/v1/maps/{seed.map_id}/panoramas/{n}.png", headers=headers),
        404,
        "panorama_not_found",
    )
    _assert_error(httpx.get(f"{server.url}/v1/nothing-here", headers=headers), 404, "not_found")


@pytest.mark.parametrize(
    "index", ["-1", "1180591620717411303424", "-1180591620717411303424", "9223372036854775807"]
)
def test_panorama_indices_out_of_any_range_answer_404(served, index):
    server, seed = served
    response = httpx.get(
        f"{server.url}/v1/maps/{seed.map_id}/panoramas/{index}.png",
        headers={"Authorization": f"Bearer {ROBOT_KEY}"},
    )
    _assert_error(
        response, 404, "panorama_not_found", f"no panorama {index}", f"0..{seed.info.n_panoramas - 1}"
    )


def test_missing_preview_png_answers_503_naming_the_map_and_the_file(served):
    server, seed = served
    url = f"{server.url}/v1/maps/{seed.map_id}/panoramas/1.png"
    headers = {"Authorization": f"Bearer {ROBOT_KEY}"}
    png = server.data_dir / "maps" / seed.map_id / "panoramas" / "00001.png"
    away = png.with_name("00001.png.away")
    png.rename(away)
    try:
        response = httpx.get(url, headers=headers)
    finally:
        away.rename(png)
    _assert_error(response, 503, "map_unavailable", f"map {seed.map_id}", "panoramas/00001.png")
    assert str(server.data_dir) not in response.json()["message"]
    assert httpx.get(url, headers=headers).status_code == 200


def test_damaged_map_file_answers_503_naming_the_file_without_server_paths(served, query_png):
    server, seed = served
    path = server.data_dir / "maps" / seed.map_id / "db" / "panoramas" / "poses.npy"
    original = path.read_bytes()
    damaged = bytearray(original)
    damaged[-1] ^= 0xFF  # the same size: only the checksum can tell
    operator = {"Authorization": f"Bearer {OPERATOR_KEY}"}
    replace_file(path, bytes(damaged))
    try:
        # A PATCH drops the loaded map: the next request loads it from disk, checksums included.
        patched = httpx.patch(
            f"{server.url}/v1/maps/{seed.map_id}", headers=operator, json={"localization": {}}
        )
        assert patched.status_code == 200, patched.text
        response = _post(
            server,
            f"/v1/maps/{seed.map_id}/relocalize",
            files={"image": ("q.png", query_png)},
            data={"camera": json.dumps(CAMERA)},
        )
    finally:
        replace_file(path, original)
    _assert_error(response, 503, "map_unavailable", f"map {seed.map_id}: db/panoramas/poses.npy", "checksum")
    message = response.json()["message"]
    assert str(server.data_dir) not in message and "/maps/" not in message, message


# --- map settings (PATCH /v1/maps/{id}) ---------------------------------------------------------------------
@pytest.mark.parametrize(
    ("localization", "words"),
    [
        ({"cluster_min_samples": 0}, ["localization.cluster_min_samples", ">= 1"]),
        ({"max_keypoints": -1}, ["localization.max_keypoints", ">= 1"]),
        ({"crop_max_keypoints": 0}, ["localization.crop_max_keypoints"]),
        ({"solver": "bogus"}, ["localization.solver", "'bogus'", "poselib"]),
        ({"gate": "sketch"}, ["localization.gate", "auto", "thresholds"]),
        ({"crop_max_side_px": 0}, ["localization.crop_max_side_px", ">= 32"]),
        ({"ransac_confidence": 5}, ["localization.ransac_confidence", "[0, 1]"]),
        ({"min_match_score": float("nan")}, ["localization.min_match_score", "finite"]),
        ({"min_match_score": 1.5}, ["localization.min_match_score", "[0, 1]"]),
        ({"min_inlier_ratio": -0.1}, ["localization.min_inlier_ratio"]),
        ({"max_view_distance_m": float("inf")}, ["localization.max_view_distance_m", "finite"]),
        ({"ransac_threshold_deg": 0}, ["localization.ransac_threshold_deg", "(0, 90)"]),
        ({"lift_radius_px": 1000}, ["localization.lift_radius_px"]),
        ({"stage1_upsample": 0}, ["localization.stage1_upsample"]),
        ({"min_inliers": -5}, ["localization.min_inliers", ">= 0"]),
    ],
)
def test_out_of_range_fine_stage_settings_answer_422_and_change_nothing(served, localization, words):
    server, seed = served
    operator = {"Authorization": f"Bearer {OPERATOR_KEY}"}
    url = f"{server.url}/v1/maps/{seed.map_id}"
    params_before = httpx.get(url, headers=operator).json()["params"]
    body = json.dumps({"localization": localization})  # NaN and Infinity as Python's json writes them
    response = httpx.patch(url, headers={**operator, "Content-Type": "application/json"}, content=body)
    _assert_error(response, 422, "invalid_params", *words)
    assert httpx.get(url, headers=operator).json()["params"] == params_before


def test_patch_with_an_empty_body_restores_the_defaults(served):
    server, seed = served
    operator = {"Authorization": f"Bearer {OPERATOR_KEY}"}
    url = f"{server.url}/v1/maps/{seed.map_id}"
    edges = {
        "min_inliers": 0,
        "min_covisibility": 0,
        "min_match_score": 0.0,
        "ransac_confidence": 1.0,
        "gate": "thresholds",
        "solver": "opencv_magsac",
        "max_tilt_deg": None,
    }
    changed = httpx.patch(url, headers=operator, json={"localization": edges})
    assert changed.status_code == 200, changed.text
    assert changed.json()["params"]["localization"] == edges
    restored = httpx.patch(url, headers=operator, json={})
    assert restored.status_code == 200, restored.text
    assert restored.json()["params"]["localization"] == {}
    again = httpx.patch(url, headers=operator, json={"localization": {}})
    assert again.status_code == 200 and again.json()["params"]["localization"] == {}


# --- map uploads -------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("parts", "status", "code", "words"),
    [
        ({"params": "{oops"}, 422, "invalid_request", ["params", "JSON"]),
        ({"params": "[1, 2]"}, 422, "invalid_request", ["params", "object"]),
        ({"params": json.dumps({"interval": 1.0})}, 422, "invalid_params", ["interval"]),
        ({"params": json.dumps({"face_px": 8})}, 422, "invalid_params", ["face_px"]),
        (
            {"params": json.dumps({"preset": "quick"})},
            422,
            "invalid_params",
            ["params.preset", "adapted-fast"],
        ),
        (
            {"params": json.dumps({"projection": {"splat_max_px": "big"}})},
            422,
            "invalid_params",
            ["splat_max_px"],
        ),
        ({"params": json.dumps({"backend": "magic"})}, 422, "invalid_params", ["backend"]),
        (
            {"params": json.dumps({"localization": {"min_match_scor": 0.3}})},
            422,
            "invalid_params",
            ["localization", "min_match_scor"],
        ),
        (
            {"params": json.dumps({"localization": {"cluster_min_samples": 0}})},
            422,
            "invalid_params",
            ["localization.cluster_min_samples", ">= 1"],
        ),
        (
            {"params": json.dumps({"localization": {"solver": "bogus"}})},
            422,
            "invalid_params",
            ["localization.solver", "bogus"],
        ),
        ({"params": DEEP_JSON}, 422, "invalid_request", ["params: JSON nested deeper than"]),
        (
            {"trajectory": b"0 0 0 0 0 0 0 1\n2 1 0 0 0 0 0 1\n1 2 0 0 0 0 0 1\n"},
            422,
            "invalid_trajectory",
            ["trajectory: line 3: timestamp 1 does not increase", "line 2"],
        ),
        (
            {"trajectory": b"# t x y z qx qy qz qw\n5 0 0 0 0 0 0 1\n5 1 0 0 0 0 0 1\n"},
            422,
            "invalid_trajectory",
            ["trajectory: line 3: timestamp 5 does not increase"],
        ),
        ({"cloud_name": "cloud.xyz"}, 422, "invalid_point_cloud", [".xyz"]),
        ({"trajectory": b"1 2 3\n4 5 6\n"}, 422, "invalid_trajectory", ["trajectory", "columns"]),
        ({"trajectory": b"0 0 0 0 0 0 0 5\n"}, 422, "invalid_trajectory", ["trajectory"]),
        ({"name": ""}, 422, "invalid_request", ["name"]),
        ({"cloud": b""}, 422, "invalid_request", ["cloud", "empty"]),
        ({"cloud": b"\0" * (MAX_CLOUD_BYTES + 1000)}, 413, "payload_too_large", ["cloud"]),
        ({"cloud": b"\0" * (MAX_CLOUD_BYTES + (60 << 20))}, 413, "payload_too_large", []),
    ],
)
def test_bad_map_uploads_answer_4xx_and_leave_nothing(served, street_files, parts, status, code, words):
    server, _seed = served
    cloud = parts.get("cloud", b"\0" * 1000)
    trajectory = parts.get("trajectory", street_files[1].read_bytes())
    files = {"cloud": (parts.get("cloud_name", "cloud.npy"), cloud), "trajectory": ("t.tum", trajectory)}
    data = {"name": parts.get("name", "bad"), **({"params": parts["params"]} if "params" in parts else {})}
    response = _post(server, "/v1/maps", OPERATOR_KEY, files=files, data=data)
    _assert_error(response, status, code, *words)
    assert sorted(p.name for p in (server.data_dir / "maps").iterdir()) == [_seed.map_id]


@pytest.mark.parametrize("what", ["trajectory 1 km away", "NaN coordinates"])
def test_a_trajectory_outside_the_cloud_or_a_cloud_without_extent_is_a_422_before_any_job(
    served, street_files, tmp_path, what
):
    """The trajectory is checked against the cloud's extent at upload (another frame or unit), and a cloud
    whose extent cannot be had is refused there too: a 422 naming the part, no map row, no files."""
    server, seed = served
    trajectory_path = street_files[1]
    cloud_path = (
        tmp_path / "small.npy"
    )  # covers the street's trajectory, small enough for this server's limit
    np.save(cloud_path, np.random.default_rng(0).uniform([-5, -10, 0, 0], [35, 10, 5, 1], (500, 4)))
    if what == "NaN coordinates":
        cloud_path = tmp_path / "nan.npy"
        np.save(cloud_path, np.full((500, 4), np.nan, dtype=np.float32))
        expected = ("invalid_point_cloud", ["cloud", "non-finite"])
    else:
        rows = np.loadtxt(trajectory_path, ndmin=2)
        rows[:, 1] += 1000.0
        trajectory_path = tmp_path / "moved.tum"
        np.savetxt(trajectory_path, rows)
        expected = ("invalid_trajectory", ["trajectory", "outside the cloud's extent", "beyond it"])
    files = {
        "cloud": (cloud_path.name, cloud_path.read_bytes()),
        "trajectory": ("t.tum", trajectory_path.read_bytes()),
    }
    response = _post(server, "/v1/maps", OPERATOR_KEY, files=files, data={"name": what})
    _assert_error(response, 422, expected[0], *expected[1])
    assert str(server.data_dir) not in response.text and str(tmp_path) not in response.text
    assert sorted(p.name for p in (server.data_dir / "maps").iterdir()) == [seed.map_id]
    with LidarRelocClient(server.url, OPERATOR_KEY) as client:
        assert [m.id for m in client.list_maps()] == [seed.map_id]


def test_map_whose_ingest_fails_is_never_served(served, street_files, query_png, tmp_path):
    server, _seed = served
    bad_cloud = tmp_path / "broken.npy"
    # Coordinates that cover the trajectory (the upload's extent check passes), intensities that are NaN:
    # only the job's full read finds them.
    points = np.random.default_rng(0).uniform([-5, -10, 0, 0], [35, 10, 5, 1], (500, 4)).astype(np.float32)
    points[:, 3] = np.nan
    np.save(bad_cloud, points)
    with LidarRelocClient(server.url, OPERATOR_KEY) as client:
        created = client.create_map(bad_cloud, street_files[1], name="broken")
        with pytest.raises(ServiceError) as failure:
            client.wait_for_job(created.job_id, timeout_s=60)
        assert "invalid_point_cloud" in failure.value.message and "NaN" in failure.value.message
        assert "/" not in failure.value.message.split(":")[1]  # no server paths in what clients see
        info = client.get_map(created.map_id)
        assert info.status == "failed" and info.n_panoramas is None
        with pytest.raises(ServiceError) as refused:
            client.relocalize(created.map_id, query_png, CAMERA)
        assert (refused.value.status, refused.value.code) == (409, "map_not_ready")
        with pytest.raises(ServiceError) as no_png:
            client.panorama_png(created.map_id, 0)
        assert no_png.value.status == 409
        assert not (server.data_dir / "maps" / created.map_id).exists()
        client.delete_map(created.map_id)
        with pytest.raises(ServiceError) as gone:
            client.get_map(created.map_id)
        assert gone.value.status == 404


def test_bad_requests_left_everything_as_it_was(served, before, query_png):
    """Runs last in this module: the same maps, no stray files, the same answer as before."""
    server, seed = served
    maps_before, result_before = before
    with LidarRelocClient(server.url, ROBOT_KEY) as client:
        maps_after = [(m.id, m.status, m.n_points, m.n_panoramas) for m in client.list_maps()]
        result_after = client.relocalize(seed.map_id, query_png, CAMERA)
    assert maps_after == maps_before
    assert sorted(p.name for p in (server.data_dir / "maps").iterdir()) == [seed.map_id]
    assert result_after.status == "localized"
    np.testing.assert_allclose(result_after.T_map_camera(), result_before.T_map_camera(), atol=1e-9)
