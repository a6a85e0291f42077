"""A small textured street (two walls and a road) as a LiDAR map, for the service tests.

The intensity texture is made of random rectangles and discs on a smooth background, so that SIFT finds
plenty of corners on the map's panoramas and on perspective renders of the map; the trajectory runs along
the street's axis at sensor height. Queries are rendered from the map itself (MapProjector), where the
method's assumptions hold exactly and the ground-truth pose is known.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from app.geometry import make_pose
from app.io.pointcloud import write_pcd
from app.io.trajectory import write_tum
from app.io.types import PinholeCamera, PointCloud, Trajectory

SENSOR_HEIGHT_M = 1.8
# Camera frame (x right, y down, z forward) looking along the map's +x axis: columns are the camera axes
# expressed in the map frame.
R_MAP_CAMERA_FORWARD = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
QUERY_CAMERA = PinholeCamera(640, 360, 420.0, 420.0, 320.0, 180.0)


def _texture(
    rng: np.random.Generator, u: np.ndarray, v: np.ndarray, extent: tuple[float, float]
) -> np.ndarray:
    """Intensity on a surface with coordinates (u, v) in metres: shapes over a smooth background."""
    value = 0.35 + 0.1 * np.sin(u * 0.7) * np.cos(v * 1.3)
    n_shapes = int(extent[0] * extent[1] * 0.9)
    centres = rng.uniform([0, 0], extent, size=(n_shapes, 2))
    sizes = rng.uniform(0.15, 0.7, size=(n_shapes, 2))
    levels = rng.choice([0.05, 0.95, 0.75, 0.15], size=n_shapes)
    kinds = rng.integers(0, 2, size=n_shapes)
    for (cu, cv), (su, sv), level, kind in zip(centres, sizes, levels, kinds, strict=True):
        if kind == 0:
            inside = (np.abs(u - cu) < su / 2) & (np.abs(v - cv) < sv / 2)
        else:
            inside = (u - cu) ** 2 + (v - cv) ** 2 < (su / 2) ** 2
        value = np.where(inside, level, value)
    return value


def make_street(
    length_m: float = 36.0,
    half_width_m: float = 5.0,
    height_m: float = 5.0,
    step_m: float = 0.05,
    seed: int = 0,
) -> PointCloud:
    rng = np.random.default_rng(seed)
    parts_xyz, parts_intensity = [], []
    u, v = np.meshgrid(np.arange(0, length_m, step_m), np.arange(0, height_m, step_m), indexing="ij")
    u, v = u.ravel(), v.ravel()
    for side in (-1.0, 1.0):
        xyz = np.stack([u - 4.0, np.full_like(u, side * half_width_m), v], axis=1)
        parts_xyz.append(xyz)
        parts_intensity.append(_texture(rng, u, v, (length_m, height_m)))
    gu, gv = np.meshgrid(
        np.arange(0, length_m, step_m), np.arange(0, 2 * half_width_m, step_m), indexing="ij"
    )
    gu, gv = gu.ravel(), gv.ravel()
    parts_xyz.append(np.stack([gu - 4.0, gv - half_width_m, np.zeros_like(gu)], axis=1))
    parts_intensity.append(_texture(rng, gu, gv, (length_m, 2 * half_width_m)))
    xyz = np.concatenate(parts_xyz)
    xyz += rng.normal(0.0, 0.004, size=xyz.shape)  # a little range noise, as a real scanner has
    intensity = np.concatenate(parts_intensity).astype(np.float32)
    return PointCloud(xyz, intensity, source="street")


def street_trajectory(start_m: float = 0.0, stop_m: float = 28.0, step_m: float = 1.0) -> Trajectory:
    xs = np.arange(start_m, stop_m + 1e-9, step_m)
    poses = np.stack([make_pose(np.eye(3), [x, 0.0, SENSOR_HEIGHT_M]) for x in xs])
    return Trajectory(poses, np.arange(len(xs), dtype=np.float64) * 0.1, source="street trajectory")


def write_street(directory: Path, seed: int = 0, **trajectory_kwargs: float) -> tuple[Path, Path]:
    directory.mkdir(parents=True, exist_ok=True)
    cloud_path, trajectory_path = directory / "street.pcd", directory / "street.tum"
    write_pcd(cloud_path, make_street(seed=seed))
    write_tum(trajectory_path, street_trajectory(**trajectory_kwargs))
    return cloud_path, trajectory_path


def query_pose(x_m: float, lateral_m: float = 0.3, yaw_deg: float = 8.0) -> np.ndarray:
    """T_map_camera of a camera at sensor height near the trajectory, looking roughly along +x."""
    yaw = np.radians(yaw_deg)
    R_yaw = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    return make_pose(R_yaw @ R_MAP_CAMERA_FORWARD, [x_m, lateral_m, SENSOR_HEIGHT_M])
