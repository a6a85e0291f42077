"""Training pairs for descriptor adaptation: a camera image and the map rendered at that camera's true pose.

Both images have the camera's (scaled) geometry, so every render pixel that shows a map point shows it at the
same pixel of the camera image: dense correspondences with no matching at all.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from app.config import CameraInputConfig
from app.errors import ImageError
from app.features.invariant import camera_to_gray
from app.io.types import PinholeCamera
from app.retrieval.query import scale_camera

Log = Callable[[str], None]


@dataclass(frozen=True)
class TrainingPair:
    """camera_gray and render_gray (H, W) uint8 of one view; valid (H, W) bool: render pixels on the map."""

    camera_gray: np.ndarray
    render_gray: np.ndarray
    valid: np.ndarray
    frame: int
    scale: float

    @property
    def valid_fraction(self) -> float:
        return float(np.mean(self.valid))


def scaled_camera(camera: PinholeCamera, scale: float) -> PinholeCamera:
    """The camera's intrinsics for its image resized by ``scale`` (sizes rounded)."""
    width, height = max(8, round(camera.width * scale)), max(8, round(camera.height * scale))
    return scale_camera(camera, width / camera.width, width, height)


def render_pair(camera_gray: np.ndarray, projector, T_map_camera: np.ndarray, camera: PinholeCamera,
                frame: int = -1, scale: float = 1.0) -> tuple[TrainingPair, object]:
    """Pair a camera image (already preprocessed, full resolution of ``camera``) with the map's render at the
    same pose, both at ``scale``; returns the pair and the Render (for its point indices)."""
    if camera_gray.shape != (camera.height, camera.width):
        raise ImageError(f"camera image is {camera_gray.shape[1]}x{camera_gray.shape[0]} but the camera is "
                         f"{camera.width}x{camera.height}", source=f"frame {frame}")
    small = scaled_camera(camera, scale)
    gray = camera_gray
    if (small.width, small.height) != (camera.width, camera.height):
        gray = cv2.resize(camera_gray, (small.width, small.height), interpolation=cv2.INTER_AREA)
    render = projector.render_perspective(T_map_camera, small)
    pair = TrainingPair(np.ascontiguousarray(gray), np.ascontiguousarray(render.image), render.point_index >= 0,
                        frame, float(scale))
    return pair, render


def kitti_pairs(sequence, frames: Sequence[int], camera_index: int, projector, scales: Sequence[float],
                camera_input: CameraInputConfig | None = None, log: Log | None = None) -> list[TrainingPair]:
    """One pair per (mapping frame, scale): the frame's camera image (preprocessed like the query path's
    camera_to_gray) and the map rendered at the frame's ground-truth camera pose."""
    camera = sequence.camera_intrinsics(camera_index)
    pairs = []
    for frame in frames:
        image = cv2.imread(str(sequence.image_path(frame, camera_index)), cv2.IMREAD_COLOR)
        if image is None:
            raise ImageError("cannot read the camera image", source=str(sequence.image_path(frame, camera_index)))
        gray = camera_to_gray(image, camera_input, source=str(sequence.image_path(frame, camera_index)))
        pose = sequence.T_world_camera(frame, camera_index)
        for scale in scales:
            pairs.append(render_pair(gray, projector, pose, camera, frame, scale)[0])
    if log is not None:
        fractions = [p.valid_fraction for p in pairs]
        log(f"pairs: {len(pairs)} ({len(frames)} frames x {len(scales)} scales), render coverage "
            f"{np.median(fractions):.2f} (median)")
    return pairs


def reprojection_error_px(render, projector, T_map_camera: np.ndarray, camera: PinholeCamera) -> np.ndarray:
    """For every render pixel on the map: distance (px) between the pixel and where its map point projects
    into ``camera`` at ``T_map_camera`` (the render's own geometry). Checks that a pair is pixel-aligned."""
    rows, cols = np.nonzero(render.point_index >= 0)
    points = projector.points_xyz(render.point_index[rows, cols])
    rotation, translation = T_map_camera[:3, :3], T_map_camera[:3, 3]
    local = (points - translation) @ rotation  # R^T (p - t), row-wise
    u = camera.fx * local[:, 0] / local[:, 2] + camera.cx
    v = camera.fy * local[:, 1] / local[:, 2] + camera.cy
    return np.hypot(u - cols, v - rows)
