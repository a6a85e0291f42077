"""Rigid-transform helpers. Project conventions:

- ``T_a_b``: 4x4 float64 mapping points in frame ``b`` to frame ``a``; quaternions (x, y, z, w) as in scipy.
- Camera frames: x right, y down, z forward (OpenCV). LiDAR / panorama frames: x forward, y left, z up.
- Every scipy cKDTree is built with ``balanced_tree=False`` (docs/decisions.md).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike
from scipy.spatial.transform import Rotation


def make_pose(rotation: np.ndarray, translation: ArrayLike) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = np.asarray(translation, dtype=np.float64).reshape(3)
    return pose


def rigid_pose_problem(pose) -> str | None:
    """Why ``pose`` is not a rigid 4x4 transform (orthonormal within 1e-3, no reflection), or None."""
    pose = np.asarray(pose, np.float64)
    if pose.shape != (4, 4):
        return f"must be 4x4, got shape {pose.shape}"
    if not np.all(np.isfinite(pose)):
        return "must be finite"
    if not np.allclose(pose[3], [0.0, 0.0, 0.0, 1.0]):
        return "its last row must be [0, 0, 0, 1]"
    rotation = pose[:3, :3]
    if not np.allclose(rotation.T @ rotation, np.eye(3), atol=1e-3) or np.linalg.det(rotation) <= 0:
        return "its upper-left 3x3 must be a rotation (orthonormal, determinant +1)"
    return None


def invert_pose(pose: np.ndarray) -> np.ndarray:
    rotation = pose[:3, :3]
    return make_pose(rotation.T, -rotation.T @ pose[:3, 3])


def transform_points(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ pose[:3, :3].T + pose[:3, 3]


def pose_from_quaternion(translation: np.ndarray, quat_xyzw: np.ndarray) -> np.ndarray:
    return make_pose(Rotation.from_quat(quat_xyzw).as_matrix(), translation)


def quaternion_xyzw(pose: np.ndarray) -> np.ndarray:
    return Rotation.from_matrix(pose[:3, :3]).as_quat()


def rotation_angle_deg(rotation_a: np.ndarray, rotation_b: np.ndarray) -> float:
    cos = (np.trace(rotation_a.T @ rotation_b) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def pose_error(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """(translation error m, rotation error deg) between two poses."""
    return (
        float(np.linalg.norm(estimate[:3, 3] - truth[:3, 3])),
        rotation_angle_deg(estimate[:3, :3], truth[:3, :3]),
    )


def map_up_direction(lidar_poses: np.ndarray) -> np.ndarray:
    """Mean z axis of the (z-up) LiDAR poses (N, 4, 4): a KITTI map's own z is not up (camera frame)."""
    up = np.asarray(lidar_poses, np.float64)[:, :3, 2].mean(axis=0)
    return up / np.linalg.norm(up)


def horizontal_basis(up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit axes (e1, e2) normal to ``up``: e1 = +x projected (+y if x is near vertical), e2 = up x e1."""
    up = np.asarray(up, np.float64) / np.linalg.norm(up)
    reference = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    first = reference - (reference @ up) * up
    first /= np.linalg.norm(first)
    return first, np.cross(up, first)


def headings_about_up_deg(directions: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Headings (deg, counter-clockwise about ``up`` from horizontal_basis's e1) of directions (..., 3)."""
    first, second = horizontal_basis(up)
    directions = np.asarray(directions, np.float64)
    return np.degrees(np.arctan2(directions @ second, directions @ first))
