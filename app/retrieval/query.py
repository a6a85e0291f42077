"""Query preprocessing: grayscale, CLAHE, and a resize to the panorama faces' angular resolution."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from app.errors import CameraError, ImageError
from app.io.types import PinholeCamera, scale_camera
from app.projection.hec import face_focal_px

# The largest working image preprocess_query makes (pixels; the service's default max_image_pixels): the
# working image is the query resized by face focal / fy, so a focal length far below the image's size asks
# for gigapixels (fy = 1e-300: more than fit in memory or in an int). The service checks the same size
# against its own max_image_pixels before it decodes the upload.
MAX_WORKING_PIXELS = 40_000_000


@dataclass(frozen=True)
class QueryImage:
    """A query ready for retrieval and matching."""

    gray: np.ndarray  # (h, w) uint8 working image
    camera_scaled: PinholeCamera  # intrinsics of gray
    scale: float  # gray pixels per input pixel
    camera: PinholeCamera
    original_gray: np.ndarray  # full resolution, CLAHE applied


def validate_camera(camera: PinholeCamera, image_shape: tuple[int, ...] | None = None) -> None:
    values = np.array([camera.fx, camera.fy, camera.cx, camera.cy], np.float64)
    if not np.all(np.isfinite(values)) or camera.fx <= 0 or camera.fy <= 0:
        raise CameraError(f"focal lengths must be finite and positive, got fx={camera.fx} fy={camera.fy}")
    if camera.width <= 0 or camera.height <= 0:
        raise CameraError(f"image size must be positive, got {camera.width}x{camera.height}")
    if image_shape is not None and (image_shape[0], image_shape[1]) != (camera.height, camera.width):
        raise CameraError(
            f"camera is {camera.width}x{camera.height} but the image is {image_shape[1]}x{image_shape[0]}"
        )


def to_gray_u8(image: np.ndarray) -> np.ndarray:
    """(H, W) uint8 from a gray or BGR(A) uint8 image; ImageError otherwise."""
    image = np.asarray(image)
    if image.dtype != np.uint8:
        raise ImageError(f"expected an 8-bit image, got dtype {image.dtype}")
    if image.ndim == 2:
        gray = image
    elif image.ndim == 3 and image.shape[2] == 3:
        gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    elif image.ndim == 3 and image.shape[2] == 4:
        gray = cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY)
    else:
        raise ImageError(f"expected an (H, W) or (H, W, 3|4) image, got shape {image.shape}")
    if gray.shape[0] < 8 or gray.shape[1] < 8:
        raise ImageError(f"image of {gray.shape[1]}x{gray.shape[0]} px is too small")
    return np.ascontiguousarray(gray)


def _size(value: float) -> str:
    return str(round(value)) if np.isfinite(value) and value < 1e9 else f"{value:.3g}"


def working_size(
    camera: PinholeCamera,
    face_px: int = 480,
    hec: bool = True,
    max_pixels: int = MAX_WORKING_PIXELS,
    source: str | None = None,
) -> tuple[float, int, int]:
    """(scale = face focal / fy, width, height) of the working image; CameraError beyond ``max_pixels``."""
    focal = face_focal_px(face_px, hec)
    scale = focal / camera.fy
    width, height = camera.width * scale, camera.height * scale
    pixels = max(8.0, width) * max(8.0, height)
    if not np.isfinite(pixels) or pixels > max_pixels:
        raise CameraError(
            f"fy={camera.fy:g} resizes the {camera.width}x{camera.height} image by {scale:.3g} "
            f"(the map faces' focal length {focal:.1f} px / fy) to a {_size(width)}x{_size(height)} "
            f"working image ({_size(pixels)} pixels), more than the limit of {max_pixels} pixels: "
            "is the focal length in pixels?",
            source=source,
        )
    return scale, max(8, round(width)), max(8, round(height))


def preprocess_query(
    image: np.ndarray,
    camera: PinholeCamera,
    face_px: int = 480,
    clahe: bool = True,
    hec: bool = True,
    clahe_clip: float = 2.5,
    clahe_tiles: int = 8,
) -> QueryImage:
    """Grayscale, CLAHE, resize so a query pixel subtends a face pixel's angle (objects keep their size)."""
    gray = to_gray_u8(image)
    validate_camera(camera, gray.shape)
    scale, width, height = working_size(camera, face_px, hec)
    if clahe:
        gray = cv2.createCLAHE(clipLimit=clahe_clip, tileGridSize=(clahe_tiles, clahe_tiles)).apply(gray)
    interpolation = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
    resized = cv2.resize(gray, (width, height), interpolation=interpolation)
    scaled = scale_camera(camera, width / camera.width, width, height)
    return QueryImage(resized, scaled, width / camera.width, camera, gray)
