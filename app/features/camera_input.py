"""The camera image as the cross-modal matcher sees it: luminance, with CLAHE like the map side's renders."""

from __future__ import annotations

import cv2
import numpy as np

from app.config import CameraInputConfig
from app.errors import ImageError

CAMERA_INPUT_MODES = ("gray", "gray_clahe")


def check_bgr(image: np.ndarray, source: str) -> np.ndarray:
    """The (H, W, 3) channels of an 8-bit colour image; ImageError otherwise."""
    image = np.asarray(image)
    if image.dtype != np.uint8:
        raise ImageError(f"expected an 8-bit image, got dtype {image.dtype}", source=source)
    if image.ndim != 3 or image.shape[2] not in (3, 4):
        raise ImageError(f"expected a colour (H, W, 3) BGR image, got shape {image.shape}", source=source)
    if image.shape[0] < 2 or image.shape[1] < 2:
        raise ImageError(f"image of {image.shape[1]}x{image.shape[0]} px is too small", source=source)
    return image[:, :, :3]


def apply_camera_clahe(image_u8: np.ndarray, clip: float, tiles: int) -> np.ndarray:
    """CLAHE with square-ish tiles, the map side's rule (app.projection.intensity.apply_clahe)."""
    height, width = image_u8.shape
    rows = max(1, int(tiles))
    cols = max(1, round(rows * width / max(height, 1)))
    return cv2.createCLAHE(clipLimit=float(clip), tileGridSize=(cols, rows)).apply(
        np.ascontiguousarray(image_u8)
    )


def camera_to_gray(
    image: np.ndarray, config: CameraInputConfig | None = None, *, source: str = "image"
) -> np.ndarray:
    """(H, W) uint8 luminance (+ CLAHE for ``gray_clahe``) of an (H, W) or (H, W, 3|4) BGR uint8 image."""
    config = config or CameraInputConfig()
    if config.mode not in CAMERA_INPUT_MODES:
        raise ImageError(
            f"unknown camera input mode {config.mode!r}, expected one of {CAMERA_INPUT_MODES}",
            source="CameraInputConfig.mode",
        )
    image = np.asarray(image)
    if image.ndim == 2:
        if image.dtype != np.uint8:
            raise ImageError(f"expected an 8-bit image, got dtype {image.dtype}", source=source)
        gray = image
    else:
        gray = cv2.cvtColor(check_bgr(image, source), cv2.COLOR_BGR2GRAY)
    if config.mode == "gray_clahe":
        gray = apply_camera_clahe(gray, config.clahe_clip, config.clahe_tiles)
    return np.ascontiguousarray(gray)
