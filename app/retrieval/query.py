"""Query preprocessing: grayscale, CLAHE, and a resize to the panorama faces' angular resolution."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from app.errors import CameraError, ImageError
from app.io.types import PinholeCamera
from app.projection.hec import face_focal_px


@dataclass(frozen=True)
class QueryImage:
    """A query ready for retrieval and matching.

    gray: (h, w) uint8 resized image; camera_scaled: intrinsics of ``gray``; scale: gray pixels per input
    pixel; camera: the input camera; original_gray: the full-resolution grayscale (CLAHE applied) for
    matching at full input resolution.
    """

    gray: np.ndarray
    camera_scaled: PinholeCamera
    scale: float
    camera: PinholeCamera
    original_gray: np.ndarray


def validate_camera(camera: PinholeCamera, image_shape: tuple[int, ...] | None = None) -> None:
    """CameraError when intrinsics are non-finite, non-positive or disagree with the image size."""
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


def scale_camera(camera: PinholeCamera, scale: float, width: int, height: int) -> PinholeCamera:
    """Intrinsics of the image resized by ``scale`` to width x height (pixel centres kept consistent)."""
    return PinholeCamera(
        width=width,
        height=height,
        fx=camera.fx * scale,
        fy=camera.fy * scale,
        cx=(camera.cx + 0.5) * scale - 0.5,
        cy=(camera.cy + 0.5) * scale - 0.5,
        distortion=camera.distortion,
    )


def preprocess_query(
    image: np.ndarray,
    camera: PinholeCamera,
    face_px: int = 480,
    clahe: bool = True,
    hec: bool = True,
    clahe_clip: float = 2.5,
    clahe_tiles: int = 8,
) -> QueryImage:
    """Grayscale, CLAHE, then resize so that one query pixel subtends the same angle as one face pixel.

    The scale is ``face_focal / fy`` with the face's focal length in pixels per radian at its centre
    (2 * face_px / pi for HEC, face_px / 2 for the plain cube): the query's vertical field of view then covers
    exactly as many rows as the same elevation range does in a face (not a stretch to 480 rows, which
    would make the same object appear at a different size in the query and in the map). Aspect is kept.
    """
    gray = to_gray_u8(image)
    validate_camera(camera, gray.shape)
    if clahe:
        gray = cv2.createCLAHE(clipLimit=clahe_clip, tileGridSize=(clahe_tiles, clahe_tiles)).apply(gray)
    scale = face_focal_px(face_px, hec) / camera.fy
    width = max(8, round(camera.width * scale))
    height = max(8, round(camera.height * scale))
    interpolation = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
    resized = cv2.resize(gray, (width, height), interpolation=interpolation)
    scaled = scale_camera(camera, width / camera.width, width, height)
    return QueryImage(resized, scaled, width / camera.width, camera, gray)
