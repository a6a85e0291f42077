"""Map-image keypoints to 3D map points through each image's per-pixel point index (-1: none drawn)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from app.errors import LidarRelocError


def _disc_offsets(radius_px: float) -> np.ndarray:
    r = int(np.floor(radius_px))
    dy, dx = np.mgrid[-r : r + 1, -r : r + 1]
    offsets = np.column_stack([dx.ravel(), dy.ravel()])
    distance2 = (offsets**2).sum(axis=1)
    keep = distance2 <= radius_px**2
    order = np.lexsort((offsets[keep, 0], offsets[keep, 1], distance2[keep]))
    return offsets[keep][order]


def lift_to_3d(
    keypoints_xy: np.ndarray, point_index: np.ndarray, radius_px: float = 2.0, *, wrap_x: bool = False
) -> np.ndarray:
    """Map-point id (N,) int64 per keypoint (N, 2) via ``point_index`` (H, W) (-1 empty), from the nearest
    drawn pixel within ``radius_px`` (-1: none); ``wrap_x``: columns wrap (full panorama)."""
    if point_index.ndim != 2:
        raise LidarRelocError(
            f"point index must be (H, W), got shape {point_index.shape}", source="lift_to_3d"
        )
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
    ids = np.asarray(point_ids, np.int64)
    if np.any(ids < 0) or np.any(ids >= len(covisibility)):
        raise LidarRelocError(f"point ids outside 0..{len(covisibility) - 1}", source="covisibility_mask")
    # Index first: a map's stored array (NpyRows) reads these rows only, not all of it (159 MB at 10 km)
    return np.asarray(covisibility[ids]) >= min_covisibility


Projection = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


def subpixel_points(
    keypoints_xy: np.ndarray,
    point_ids: np.ndarray,
    point_index: np.ndarray,
    project: Projection,
    points_xyz: np.ndarray,
    radius_px: float = 4.0,
    neighbours: int = 3,
    band_m: float = 0.25,
    band_rel: float = 0.05,
) -> np.ndarray:
    """(N, 3) points under each keypoint (NaN where ``point_ids`` is -1): the inverse-distance mean of the
    ``neighbours`` nearest projections (``project``: points -> (pixels (M, 2), range (M,))) among points
    drawn within ``radius_px`` on the lifted point's surface (why: docs/decisions.md)."""
    keypoints = np.asarray(keypoints_xy, np.float64).reshape(-1, 2)
    anchors = np.asarray(point_ids, np.int64)
    out = np.full((len(keypoints), 3), np.nan)
    lifted = anchors >= 0
    if not lifted.any():
        return out
    keypoints, anchors = keypoints[lifted], anchors[lifted]
    height, width = point_index.shape
    offsets = _disc_offsets(radius_px)
    x = np.rint(keypoints[:, 0]).astype(np.int64)[:, None] + offsets[None, :, 0]
    y = np.rint(keypoints[:, 1]).astype(np.int64)[:, None] + offsets[None, :, 1]
    inside = (x >= 0) & (x < width) & (y >= 0) & (y < height)
    ids = np.full(x.shape, -1, np.int64)
    ids[inside] = point_index[y[inside], x[inside]]
    unique, inverse = np.unique(np.concatenate([ids[ids >= 0], anchors]), return_inverse=True)
    xy, depth = project(points_xyz[unique])
    slot = np.full(ids.shape, -1, np.int64)
    slot[ids >= 0] = inverse[: np.count_nonzero(ids >= 0)]
    anchor_depth = depth[inverse[np.count_nonzero(ids >= 0) :]]
    valid = slot >= 0
    safe = np.maximum(slot, 0)
    distance = np.linalg.norm(xy[safe] - keypoints[:, None, :], axis=2)
    same_surface = (
        np.abs(depth[safe] - anchor_depth[:, None]) <= np.maximum(band_m, band_rel * anchor_depth)[:, None]
    )
    distance = np.where(valid & same_surface & np.isfinite(distance), distance, np.inf)
    # A point drawn as a splat fills several pixels of the neighbourhood: count each point once.
    order = np.argsort(distance, axis=1, kind="stable")
    distance = np.take_along_axis(distance, order, axis=1)
    sorted_ids = np.take_along_axis(ids, order, axis=1)
    repeated = np.zeros_like(valid)
    repeated[:, 1:] = sorted_ids[:, 1:] == sorted_ids[:, :-1]
    distance[repeated] = np.inf
    order2 = np.argsort(distance, axis=1, kind="stable")[:, :neighbours]
    nearest_distance = np.take_along_axis(distance, order2, axis=1)
    nearest_ids = np.take_along_axis(sorted_ids, order2, axis=1)
    weights = np.where(np.isfinite(nearest_distance), 1.0 / np.maximum(nearest_distance, 0.05), 0.0)
    total = weights.sum(axis=1)
    positions = (points_xyz[np.maximum(nearest_ids, 0)] * weights[:, :, None]).sum(axis=1) / np.maximum(
        total, 1e-12
    )[:, None]
    # No usable neighbour (e.g. the anchor does not project): keep the lifted point itself.
    positions[total == 0] = points_xyz[anchors[total == 0]]
    out[lifted] = positions
    return out
