"""Constructed 2D-3D scenes with a known camera pose, shared by the localization tests."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from app.geometry import invert_pose, make_pose
from app.io.types import PinholeCamera, PointCloud
from app.localization.views import level_camera_pose

KITTI_LIKE = PinholeCamera(width=1241, height=376, fx=718.856, fy=718.856, cx=607.19, cy=185.22)


@dataclass
class Scene:
    camera: PinholeCamera
    T_map_camera: np.ndarray
    points_2d: np.ndarray  # observed (possibly distorted, noisy, with outliers)
    points_3d: np.ndarray
    is_outlier: np.ndarray


def make_scene(
    n: int = 300,
    noise_px: float = 0.0,
    outlier_frac: float = 0.0,
    seed: int = 0,
    camera: PinholeCamera = KITTI_LIKE,
    T_map_camera: np.ndarray | None = None,
) -> Scene:
    """Map points 4-40 m in front of a camera at a random pose (or ``T_map_camera``); pixels projected
    with cv2 (distortion included), Gaussian noise, and a fraction replaced by uniformly random pixels."""
    rng = np.random.default_rng(seed)
    random_pose = make_pose(Rotation.from_rotvec(rng.normal(0, 0.6, 3)).as_matrix(), rng.uniform(-20, 20, 3))
    T_map_camera = random_pose if T_map_camera is None else np.asarray(T_map_camera, np.float64)
    depth = rng.uniform(4.0, 40.0, n)
    pixels = np.column_stack([rng.uniform(0, camera.width, n), rng.uniform(0, camera.height, n)])
    rays = np.column_stack(
        [(pixels[:, 0] - camera.cx) / camera.fx, (pixels[:, 1] - camera.cy) / camera.fy, np.ones(n)]
    )
    in_camera = rays * depth[:, None]
    points_3d = in_camera @ T_map_camera[:3, :3].T + T_map_camera[:3, 3]
    T_camera_map = invert_pose(T_map_camera)
    rvec = cv2.Rodrigues(T_camera_map[:3, :3])[0]
    observed, _ = cv2.projectPoints(
        points_3d,
        rvec,
        T_camera_map[:3, 3],
        camera.K,
        np.asarray(camera.distortion, np.float64) if camera.distortion else None,
    )
    observed = observed.reshape(-1, 2) + rng.normal(0, noise_px, (n, 2))
    is_outlier = rng.random(n) < outlier_frac
    observed[is_outlier] = np.column_stack(
        [rng.uniform(0, camera.width, is_outlier.sum()), rng.uniform(0, camera.height, is_outlier.sum())]
    )
    return Scene(camera, T_map_camera, observed, points_3d, is_outlier)


def level_camera(heading_deg: float, tilt_deg: float, position: np.ndarray) -> np.ndarray:
    """T_map_camera of a camera facing ``heading_deg`` about the map's z (up), pitched by ``tilt_deg``."""
    heading = np.radians(heading_deg)
    level = level_camera_pose(
        make_pose(np.eye(3), position), np.array([np.cos(heading), np.sin(heading), 0.0])
    )
    pitch = Rotation.from_euler("x", tilt_deg, degrees=True).as_matrix()
    return level @ make_pose(pitch, np.zeros(3))


def blob_texture(width: int, height: int, rng: np.random.Generator) -> np.ndarray:
    """float32 (height, width) in [0, 1]: smooth blobs at three scales (features at any zoom)."""
    image = np.zeros((height, width), np.float32)
    for sigma in (1.5, 4.0, 10.0):
        image += cv2.GaussianBlur(rng.normal(0, 1, (height, width)).astype(np.float32), (0, 0), sigma) * sigma
    return (image - image.min()) / (image.max() - image.min())


def street_cloud(
    spacing_m: float = 0.05,
    length_m: float = 40.0,
    half_width_m: float = 6.0,
    wall_height_m: float = 5.0,
    seed: int = 0,
) -> PointCloud:
    """A straight street along x: textured ground (z = 0) between two textured walls (y = +-half_width),
    points on a grid of ``spacing_m`` (like a voxelized map), intensity = the texture."""
    rng = np.random.default_rng(seed)
    xs = np.arange(-length_m / 2, length_m / 2, spacing_m)
    ys = np.arange(-half_width_m, half_width_m, spacing_m)
    zs = np.arange(0.0, wall_height_m, spacing_m)
    gx, gy = np.meshgrid(xs, ys)
    parts = [np.column_stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)])]
    intensities = [blob_texture(len(xs), len(ys), rng).ravel()]
    for side in (-1.0, 1.0):
        wx, wz = np.meshgrid(xs, zs)
        parts.append(np.column_stack([wx.ravel(), np.full(wx.size, side * half_width_m), wz.ravel()]))
        intensities.append(blob_texture(len(xs), len(zs), rng).ravel())
    xyz = np.vstack(parts)
    return PointCloud(xyz, np.concatenate(intensities).astype(np.float32), source="street")


def street_database(out_dir):
    """Three panoramas 3 m apart along street_cloud(), SIFT features (no model file needed)."""
    from app.config import MapDatabaseConfig, ProjectionConfig
    from app.features.classical import OpenCVBackend
    from app.io.types import Trajectory
    from app.mapdb import build_map_database

    poses = np.stack([make_pose(np.eye(3), [x, 0.0, 1.7]) for x in (-3.0, 0.0, 3.0)])
    config = MapDatabaseConfig(projection=ProjectionConfig(interval_m=3.0), backend="sift")
    return build_map_database(
        street_cloud(), Trajectory(poses, source="street"), out_dir, config, backend=OpenCVBackend("sift")
    )
