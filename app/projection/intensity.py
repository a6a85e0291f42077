"""Intensity normalization: rank equalization over the whole map, and CLAHE per rendered image."""

from __future__ import annotations

import cv2
import numpy as np
from scipy.stats import rankdata

from app.errors import PointCloudError


def equalize_map_intensity(intensity: np.ndarray, *, source: str = "") -> np.ndarray:
    """Rank equalization of a whole map's intensities to float32 [0, 1]: uniform whatever the sensor scale."""
    values = _checked_intensity(intensity, source)
    if values.size == 1:
        return np.zeros(1, dtype=np.float32)
    ranks = rankdata(values, method="average")  # 1..N, ties share their mean rank
    return ((ranks - 1.0) / (values.size - 1)).astype(np.float32)


def rescale_map_intensity(intensity: np.ndarray, *, source: str = "") -> np.ndarray:
    """Linear min-max rescale to [0, 1] (the ablation without equalization)."""
    values = _checked_intensity(intensity, source).astype(np.float64)
    low, high = float(values.min()), float(values.max())
    if high <= low:
        return np.zeros(values.shape, dtype=np.float32)
    return ((values - low) / (high - low)).astype(np.float32)


def smooth_intensity_in_voxels(xyz: np.ndarray, intensity: np.ndarray, voxel_m: float) -> np.ndarray:
    """Each point's intensity replaced by the mean of the points in its ``voxel_m`` cube (0: unchanged).
    Why: HDL-64E returns of one surface scatter from scan to scan; their render is speckle, not texture."""
    if voxel_m <= 0:
        return intensity
    keys = np.floor(np.asarray(xyz, np.float64) / voxel_m).astype(np.int64)
    _, cell, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    cell = cell.ravel()
    sums = np.bincount(cell, weights=np.asarray(intensity, np.float64), minlength=len(counts))
    return (sums / counts)[cell].astype(np.float32)


def apply_clahe(image_u8: np.ndarray, clip: float, tiles: int) -> np.ndarray:
    """OpenCV CLAHE on an 8-bit gray image, ``tiles`` tile rows of about square tiles."""
    if image_u8.dtype != np.uint8 or image_u8.ndim != 2:
        raise ValueError(f"apply_clahe expects a 2-D uint8 image, got {image_u8.dtype} {image_u8.shape}")
    height, width = image_u8.shape
    rows = max(1, int(tiles))
    cols = max(1, round(rows * width / max(height, 1)))
    clahe = cv2.createCLAHE(clipLimit=float(clip), tileGridSize=(cols, rows))
    return clahe.apply(image_u8)


def _checked_intensity(intensity: np.ndarray, source: str) -> np.ndarray:
    values = np.asarray(intensity)
    if values.ndim != 1 or values.size == 0:
        raise PointCloudError(
            f"intensity must be a non-empty 1-D array, got shape {values.shape}", source=source
        )
    if not np.all(np.isfinite(values)):
        raise PointCloudError(
            f"{int(np.sum(~np.isfinite(values)))} intensities are NaN or Inf", source=source
        )
    return values
