"""Training pairs whose render is made away from the camera (a panorama is never at the camera's pose), with
each render pixel's camera pixel through its map point (TrainingPair.camera_xy). Measured as a general-model
lever in docs/results.md (stop 27) and not kept, so it lives here; the training loop takes such pairs.

research/town_pairs.py --view-offset M:DEG writes them for synthetic towns.
"""

from __future__ import annotations

import numpy as np

from app.features.adapt.pairs import TrainingPair, render_pair, scaled_camera
from app.io.types import PinholeCamera
from app.localization.views import project_to_camera


def camera_perturbation(offset_m: float, offset_deg: float, rng: np.random.Generator) -> np.ndarray:
    """4x4 T_camera_render: a viewpoint within ``offset_m`` in the camera's horizontal plane (x, z; a tenth of
    it vertically) turned up to ``offset_deg`` about its vertical axis, as a panorama is off the camera."""
    radius, angle = offset_m * np.sqrt(rng.uniform()), rng.uniform(0.0, 2.0 * np.pi)
    yaw = np.deg2rad(rng.uniform(-offset_deg, offset_deg))
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]
    T[:3, 3] = [radius * np.cos(angle), rng.uniform(-0.1, 0.1) * offset_m, radius * np.sin(angle)]
    return T


def camera_pixels_of_render(
    render, projector, T_map_camera: np.ndarray, camera: PinholeCamera, true_render, depth_band_m: float = 0.3
) -> np.ndarray:
    """(H, W, 2) float32 camera pixel of each render pixel's map point (NaN: empty, outside the camera, or
    behind a nearer map surface in ``true_render``, the map rendered at the camera's own pose)."""
    height, width = render.point_index.shape
    out = np.full((height, width, 2), np.nan, np.float32)
    rows, cols = np.nonzero(render.point_index >= 0)
    if rows.size == 0:
        return out
    xy, z = project_to_camera(T_map_camera, camera, projector.points_xyz(render.point_index[rows, cols]))
    u, v = xy[:, 0], xy[:, 1]
    with np.errstate(invalid="ignore"):
        inside = (z > 0.1) & (u >= 0) & (u <= camera.width - 1) & (v >= 0) & (v <= camera.height - 1)
    ui, vi = np.rint(u[inside]).astype(int), np.rint(v[inside]).astype(int)
    nearest = true_render.depth[vi, ui]
    seen = (nearest <= 0) | (z[inside] <= nearest * 1.05 + depth_band_m)  # not behind another surface
    keep = np.flatnonzero(inside)[seen]
    out[rows[keep], cols[keep], 0] = u[keep]
    out[rows[keep], cols[keep], 1] = v[keep]
    return out


def offset_render_pair(
    camera_gray: np.ndarray,
    projector,
    T_map_camera: np.ndarray,
    camera: PinholeCamera,
    T_camera_render: np.ndarray,
    frame: int = -1,
    scale: float = 1.0,
) -> TrainingPair:
    """The camera image against the map rendered from ``T_map_camera @ T_camera_render`` (another viewpoint,
    same intrinsics), with each render pixel's camera pixel (``camera_xy``)."""
    pair, true_render = render_pair(camera_gray, projector, T_map_camera, camera, frame, scale)
    small = scaled_camera(camera, scale)
    render = projector.render_perspective(T_map_camera @ T_camera_render, small)
    camera_xy = camera_pixels_of_render(render, projector, T_map_camera, small, true_render)
    return TrainingPair(
        pair.camera_gray,
        np.ascontiguousarray(render.image),
        np.isfinite(camera_xy[..., 0]),
        frame,
        float(scale),
        camera_xy,
    )
