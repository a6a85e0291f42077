"""Constructed 2D-3D scenes with a known camera pose, shared by the localization tests."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from app.geometry import invert_pose, make_pose
from app.io.types import PinholeCamera

KITTI_LIKE = PinholeCamera(width=1241, height=376, fx=718.856, fy=718.856, cx=607.19, cy=185.22)


@dataclass
class Scene:
    camera: PinholeCamera
    T_map_camera: np.ndarray
    points_2d: np.ndarray  # observed (possibly distorted, noisy, with outliers)
    points_3d: np.ndarray
    is_outlier: np.ndarray


def make_scene(n: int = 300, noise_px: float = 0.0, outlier_frac: float = 0.0, seed: int = 0,
               camera: PinholeCamera = KITTI_LIKE) -> Scene:
    """Map points 4-40 m in front of a camera at a random pose; pixels projected with cv2 (distortion
    included), Gaussian noise, and a fraction replaced by uniformly random pixels (outliers)."""
    rng = np.random.default_rng(seed)
    T_map_camera = make_pose(Rotation.from_rotvec(rng.normal(0, 0.6, 3)).as_matrix(), rng.uniform(-20, 20, 3))
    depth = rng.uniform(4.0, 40.0, n)
    pixels = np.column_stack([rng.uniform(0, camera.width, n), rng.uniform(0, camera.height, n)])
    rays = np.column_stack([(pixels[:, 0] - camera.cx) / camera.fx, (pixels[:, 1] - camera.cy) / camera.fy,
                            np.ones(n)])
    in_camera = rays * depth[:, None]
    points_3d = in_camera @ T_map_camera[:3, :3].T + T_map_camera[:3, 3]
    T_camera_map = invert_pose(T_map_camera)
    rvec = cv2.Rodrigues(T_camera_map[:3, :3])[0]
    observed, _ = cv2.projectPoints(points_3d, rvec, T_camera_map[:3, 3], camera.K,
                                    np.asarray(camera.distortion, np.float64) if camera.distortion else None)
    observed = observed.reshape(-1, 2) + rng.normal(0, noise_px, (n, 2))
    is_outlier = rng.random(n) < outlier_frac
    observed[is_outlier] = np.column_stack([rng.uniform(0, camera.width, is_outlier.sum()),
                                            rng.uniform(0, camera.height, is_outlier.sum())])
    return Scene(camera, T_map_camera, observed, points_3d, is_outlier)
