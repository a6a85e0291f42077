"""Checks on uploaded parts before any heavy work: sizes, image header, JSON parts, file formats.

Why header first: a small file that decodes to gigapixels is refused with 413 before anything is allocated.
"""

from __future__ import annotations

import io
import json
import shutil
from pathlib import Path
from typing import BinaryIO, TypeVar

import numpy as np
from pydantic import BaseModel, ValidationError

from app.api.errors import ApiError
from app.api.models import CameraIn
from app.errors import CameraError
from app.retrieval.query import working_size

ModelT = TypeVar("ModelT", bound=BaseModel)

IMAGE_FORMATS = {"PNG": "png", "JPEG": "jpeg"}
CLOUD_SUFFIXES = (".pcd", ".ply", ".las", ".laz", ".bin", ".npy", ".npz")
TRAJECTORY_SUFFIXES = (".txt", ".tum", ".kitti", ".csv", "")
COPY_CHUNK = 1 << 20
# The deepest JSON part accepted: every request model is at most 3 levels deep (params.localization.x).
MAX_JSON_DEPTH = 16


def too_large(what: str, size: int, limit: int, unit: str = "bytes") -> ApiError:
    return ApiError(413, "payload_too_large", f"{what}: {size} {unit} exceeds the limit of {limit} {unit}")


def _nesting_depth(value: object) -> int:
    """Nesting depth of arrays and objects in a decoded JSON value (0 for a scalar)."""
    deepest, stack = 0, [(value, 1)]
    while stack:
        item, depth = stack.pop()
        children = item.values() if isinstance(item, dict) else item if isinstance(item, list) else None
        if children is not None:
            deepest = max(deepest, depth)
            stack.extend((child, depth + 1) for child in children)
    return deepest


def _load_json(name: str, raw: str | None) -> object | None:
    """A form field's decoded JSON (None when blank); 422 when malformed or deeper than MAX_JSON_DEPTH.

    Why the depth cap: json.loads raises RecursionError from ~1000 levels, which would be a 500."""
    if raw is None or raw.strip() == "":
        return None
    too_deep = ApiError(
        422, "invalid_request", f"{name}: JSON nested deeper than {MAX_JSON_DEPTH} levels of arrays/objects"
    )
    try:
        value = json.loads(raw)
    except json.JSONDecodeError as exc:
        raise ApiError(
            422, "invalid_request", f"{name}: not valid JSON ({exc.msg} at char {exc.pos})"
        ) from None
    except RecursionError:
        raise too_deep from None
    if _nesting_depth(value) > MAX_JSON_DEPTH:
        raise too_deep
    return value


def parse_json_part(name: str, raw: str | None, model: type[ModelT]) -> ModelT | None:
    """A JSON form field validated against ``model``; 422 naming the field and the problem."""
    value = _load_json(name, raw)
    if value is None:
        return None
    try:
        return model.model_validate(value)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"])
        code = "invalid_camera" if model is CameraIn else "invalid_request"
        raise ApiError(422, code, f"{name}{'.' + where if where else ''}: {first['msg']}") from None


def parse_camera(raw: str | None) -> CameraIn:
    """The required ``camera`` JSON field (422 invalid_camera when absent or invalid)."""
    camera = parse_json_part("camera", raw, CameraIn)
    if camera is None:
        raise ApiError(422, "invalid_camera", "camera: required")
    return camera


def parse_params(raw: str | None) -> dict:
    """The map upload's ``params`` field: a JSON object (empty when absent)."""
    value = _load_json("params", raw)
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise ApiError(422, "invalid_request", f"params: expected a JSON object, got {type(value).__name__}")
    return value


def check_image_header(data: bytes, max_bytes: int, max_pixels: int) -> tuple[int, int]:
    """(width, height) of a PNG/JPEG from its header; 413 over the byte/pixel limits, 422 otherwise bad."""
    from PIL import Image

    if len(data) > max_bytes:
        raise too_large("image", len(data), max_bytes)
    if not data:
        raise ApiError(422, "invalid_image", "image: the upload is empty")
    try:
        with Image.open(io.BytesIO(data)) as header:  # reads the header only
            kind, (width, height) = header.format, header.size
    except Image.DecompressionBombError:
        raise ApiError(
            413, "payload_too_large", f"image: more pixels than the limit of {max_pixels}"
        ) from None
    except Exception:  # noqa: BLE001 - PIL raises several types for unreadable data
        raise ApiError(422, "invalid_image", "image: not a readable PNG or JPEG file") from None
    if kind not in IMAGE_FORMATS:
        raise ApiError(422, "invalid_image", f"image: format {kind} is not accepted (PNG or JPEG)")
    if width * height > max_pixels:
        raise too_large(f"image ({width}x{height})", width * height, max_pixels, "pixels")
    return width, height


def check_camera_fits_image(camera: CameraIn, width: int, height: int) -> None:
    if (camera.width, camera.height) != (width, height):
        raise ApiError(
            422,
            "invalid_camera",
            f"camera: width x height {camera.width}x{camera.height} "
            f"differs from the image's {width}x{height}",
        )
    if not (0 < camera.cx < width and 0 < camera.cy < height):
        raise ApiError(
            422,
            "invalid_camera",
            f"camera: principal point ({camera.cx}, {camera.cy}) lies outside the {width}x{height} image",
        )


def check_working_size(camera: CameraIn, face_px: int, hec: bool, max_pixels: int) -> None:
    """422 invalid_camera when the working image (resized to the map faces' focal length) exceeds
    ``max_pixels``: the upload limit does not bound it (fy = 30 would cost ~2 GB for a VGA image)."""
    try:
        working_size(camera.to_camera(), face_px, hec, max_pixels, source="camera")
    except CameraError as exc:
        raise ApiError(422, "invalid_camera", str(exc)) from None


def decode_image(data: bytes) -> np.ndarray:
    """Decode to 8-bit gray (H, W) or BGR (H, W, 3)."""
    import cv2

    image: np.ndarray | None = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ApiError(422, "invalid_image", "image: the file is corrupt (decoding failed)")
    if image.dtype == np.uint16:  # 16-bit PNG: keep the top 8 bits
        image = (image >> 8).astype(np.uint8)
    if image.ndim == 3 and image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    if image.dtype != np.uint8 or image.ndim not in (2, 3):
        raise ApiError(422, "invalid_image", f"image: unsupported pixel layout {image.shape} {image.dtype}")
    return image


def upload_suffix(filename: str | None, allowed: tuple[str, ...], field: str, code: str) -> str:
    suffix = Path(filename or "").suffix.lower()
    if suffix not in allowed:
        shown = ", ".join(s or "(none)" for s in allowed)
        raise ApiError(422, code, f"{field}: file type '{suffix or '(none)'}' is not accepted ({shown})")
    return suffix


def copy_limited(source: BinaryIO, destination: Path, limit: int, field: str) -> int:
    """Copy an upload to ``destination`` refusing more than ``limit`` bytes (413); returns the size."""
    size = 0
    with destination.open("wb") as out:
        while chunk := source.read(COPY_CHUNK):
            size += len(chunk)
            if size > limit:
                raise too_large(field, size, limit)
            out.write(chunk)
    if size == 0:
        raise ApiError(422, "invalid_request", f"{field}: the upload is empty")
    return size


def remove_tree(path: Path) -> None:
    shutil.rmtree(path, ignore_errors=True)
