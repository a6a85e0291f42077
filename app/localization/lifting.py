"""From 2D map-image keypoints to 3D map points, and the covisibility inlier selection.

Every map image (panorama, window crop, perspective render) comes with a per-pixel index into the map
cloud (-1 where no point was drawn). A keypoint lifts to the point drawn at its pixel, or, when that pixel
is empty (detectors like corners on the edge of a hole), to the nearest drawn pixel within a small radius.
"""

from __future__ import annotations

import numpy as np

from app.errors import LidarRelocError


def _disc_offsets(radius_px: float) -> np.ndarray:
    """(K, 2) integer (dx, dy) offsets within the radius, nearest first (ties in a fixed order)."""
    r = int(np.floor(radius_px))
    dy, dx = np.mgrid[-r : r + 1, -r : r + 1]
    offsets = np.column_stack([dx.ravel(), dy.ravel()])
    distance2 = (offsets**2).sum(axis=1)
    keep = distance2 <= radius_px**2
    order = np.lexsort((offsets[keep, 0], offsets[keep, 1], distance2[keep]))
    return offsets[keep][order]


def lift_to_3d(keypoints_xy: np.ndarray, point_index: np.ndarray, radius_px: float = 2.0, *,
               wrap_x: bool = False) -> np.ndarray:
    """Map-point id (N,) int64 for each (N, 2) keypoint x, y (pixel centres at integers) of an image whose
    per-pixel point index is ``point_index`` (H, W), -1 empty; -1 where no drawn pixel lies within
    ``radius_px`` of the keypoint. ``wrap_x``: columns wrap around (a full panorama)."""
    if point_index.ndim != 2:
        raise LidarRelocError(f"point index must be (H, W), got shape {point_index.shape}", source="lift_to_3d")
    keypoints = np.asarray(keypoints_xy, np.float64).reshape(-1, 2)
    if len(keypoints) == 0:
        return np.zeros((0,), np.int64)
    if not np.all(np.isfinite(keypoints)):
        raise LidarRelocError("keypoints contain NaN or inf", source="lift_to_3d")
    height, width = point_index.shape
    offsets = _disc_offsets(max(float(radius_px), 0.0))
    x = np.rint(keypoints[:, 0]).astype(np.int64)[:, None] + offsets[None, :, 0]
    y = np.rint(keypoints[:, 1]).astype(np.int64)[:, None] + offsets[None, :, 1]
    inside = (y >= 0) & (y < height)
    if wrap_x:
        x = np.mod(x, width)
    else:
        inside &= (x >= 0) & (x < width)
    ids = np.full(x.shape, -1, np.int64)
    ids[inside] = point_index[y[inside], x[inside]]
    valid = ids >= 0
    first = np.argmax(valid, axis=1)  # offsets are nearest first
    lifted = ids[np.arange(len(ids)), first]
    lifted[~valid.any(axis=1)] = -1
    return lifted


def covisibility_mask(point_ids: np.ndarray, covisibility: np.ndarray, min_covisibility: int) -> np.ndarray:
    """True for correspondences whose map point is seen in at least ``min_covisibility`` panoramas.

    Points seen from few panoramas are mostly transient (moving objects), thin or far structure, or lie on
    occlusion edges where the splat of a nearer point hides them; their matches are unreliable."""
    ids = np.asarray(point_ids, np.int64)
    if np.any(ids < 0) or np.any(ids >= len(covisibility)):
        raise LidarRelocError(f"point ids outside 0..{len(covisibility) - 1}", source="covisibility_mask")
    return np.asarray(covisibility)[ids] >= min_covisibility
