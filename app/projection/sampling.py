"""Projection poses sampled along a trajectory at a fixed arc length."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from app.errors import TrajectoryError
from app.io.types import Trajectory


def sample_poses_by_distance(trajectory: Trajectory, interval_m: float = 1.0) -> np.ndarray:
    """(M, 4, 4) poses every ``interval_m`` of arc length from the first pose (linear position, slerp)."""
    poses = np.asarray(trajectory.poses, dtype=np.float64)
    source = trajectory.source
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or poses.shape[0] == 0:
        raise TrajectoryError(f"expected (N, 4, 4) poses with N >= 1, got shape {poses.shape}", source=source)
    if not np.all(np.isfinite(poses)):
        raise TrajectoryError("trajectory poses contain NaN or Inf", source=source)
    if not (np.isfinite(interval_m) and interval_m > 0):
        raise TrajectoryError(f"the sampling interval must be positive, got {interval_m}", source=source)

    positions = poses[:, :3, 3]
    steps = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    moving = np.concatenate([[True], steps > 1e-9])  # Slerp needs strictly increasing arc lengths
    poses, positions = poses[moving], positions[moving]
    arc = np.concatenate([[0.0], np.cumsum(steps[moving[1:]])])
    if len(poses) == 1:
        return poses[:1].copy()

    targets = np.arange(0.0, arc[-1] + 1e-9, interval_m)
    rotations = Rotation.from_matrix(_orthonormalize(poses[:, :3, :3]))
    out = np.tile(np.eye(4), (targets.size, 1, 1))
    out[:, :3, :3] = Slerp(arc, rotations)(np.minimum(targets, arc[-1])).as_matrix()
    for axis in range(3):
        out[:, axis, 3] = np.interp(targets, arc, positions[:, axis])
    return out


def _orthonormalize(rotations: np.ndarray) -> np.ndarray:
    """Nearest rotation matrices (SVD): trajectory files round their 3x3 blocks to a few digits."""
    u, _, vt = np.linalg.svd(rotations)
    fixed = u @ vt
    flip = np.linalg.det(fixed) < 0
    u[flip, :, -1] *= -1
    return u @ vt
