"""Trajectory readers/writer: TUM (``t x y z qx qy qz qw``) and KITTI (3×4 row-major ``T_world_sensor``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from app.errors import TrajectoryError
from app.geometry import pose_from_quaternion, quaternion_xyzw
from app.io.types import PointCloud, Trajectory

# 1e-3 accepts 6-digit files and still rejects swapped columns or a missing component.
UNIT_TOLERANCE = 1e-3
# Slack around the cloud's box for trajectory positions; a wrong frame or unit is off by far more.
DEFAULT_FIT_MARGIN_M = 5.0


def _numeric_rows(path: Path, n_columns: tuple[int, ...]) -> tuple[np.ndarray, list[int]]:
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as error:
        raise TrajectoryError(f"unreadable trajectory file ({error})", source=str(path)) from error
    rows: list[list[float]] = []
    line_numbers: list[int] = []
    for number, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        fields = stripped.replace(",", " ").split()
        if len(fields) not in n_columns:
            expected = " or ".join(str(n) for n in n_columns)
            raise TrajectoryError(
                f"line {number}: expected {expected} columns, got {len(fields)}", source=str(path)
            )
        try:
            values = [float(field) for field in fields]
        except ValueError:
            raise TrajectoryError(
                f"line {number}: not a number in '{stripped[:80]}'", source=str(path)
            ) from None
        if not np.all(np.isfinite(values)):
            raise TrajectoryError(f"line {number}: NaN/Inf value", source=str(path))
        rows.append(values)
        line_numbers.append(number)
    if not rows:
        raise TrajectoryError("no poses in the file", source=str(path))
    return np.asarray(rows, dtype=np.float64), line_numbers


def read_tum(path: str | Path) -> Trajectory:
    path = Path(path)
    rows, line_numbers = _numeric_rows(path, (8,))
    times = rows[:, 0]
    backwards = np.flatnonzero(np.diff(times) <= 0)
    if backwards.size:  # shuffled or duplicated lines: the poses are read in file order as a path
        i = backwards[0] + 1
        raise TrajectoryError(
            f"line {line_numbers[i]}: timestamp {times[i]:.9g} does not increase on the previous pose's "
            f"{times[i - 1]:.9g} (line {line_numbers[i - 1]}); "
            "TUM poses must be in time order, each time once",
            source=str(path),
        )
    quaternions = rows[:, 4:8]
    norms = np.linalg.norm(quaternions, axis=1)
    bad = np.flatnonzero(np.abs(norms - 1.0) > UNIT_TOLERANCE)
    if bad.size:
        raise TrajectoryError(
            f"line {line_numbers[bad[0]]}: quaternion norm {norms[bad[0]]:.6f} is not 1", source=str(path)
        )
    quaternions = quaternions / norms[:, None]
    poses = np.stack([pose_from_quaternion(t, q) for t, q in zip(rows[:, 1:4], quaternions, strict=True)])
    return Trajectory(poses, rows[:, 0].copy(), str(path))


def _check_rotations(poses: np.ndarray, line_numbers: list[int], source: str) -> None:
    rotations = poses[:, :3, :3]
    gram_error = np.abs(rotations @ rotations.transpose(0, 2, 1) - np.eye(3)).max(axis=(1, 2))
    determinants = np.linalg.det(rotations)
    bad = np.flatnonzero((gram_error > UNIT_TOLERANCE) | (determinants <= 0))
    if bad.size:
        i = bad[0]
        raise TrajectoryError(
            f"line {line_numbers[i]}: rotation is not orthonormal (|R Rᵀ − I| = {gram_error[i]:.2g}, "
            f"det = {determinants[i]:.4f})",
            source=source,
        )


def read_kitti_poses(path: str | Path, timestamps: np.ndarray | None = None) -> Trajectory:
    """KITTI poses: one 3×4 row-major ``T_world_sensor`` per line; timestamps (times.txt) optional."""
    path = Path(path)
    rows, line_numbers = _numeric_rows(path, (12,))
    poses = np.tile(np.eye(4), (rows.shape[0], 1, 1))
    poses[:, :3, :] = rows.reshape(-1, 3, 4)
    _check_rotations(poses, line_numbers, str(path))
    if timestamps is not None and len(timestamps) != len(poses):
        raise TrajectoryError(f"{len(poses)} poses but {len(timestamps)} timestamps", source=str(path))
    return Trajectory(poses, None if timestamps is None else np.asarray(timestamps, float), str(path))


def read_trajectory(path: str | Path, fmt: str = "auto") -> Trajectory:
    """Read a trajectory as TUM or KITTI; ``fmt="auto"`` decides by the first data line (8 vs 12 columns)."""
    path = Path(path)
    if fmt == "tum":
        return read_tum(path)
    if fmt == "kitti":
        return read_kitti_poses(path)
    if fmt != "auto":
        raise TrajectoryError(
            f"unknown trajectory format '{fmt}' (expected auto, tum or kitti)", source=str(path)
        )
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as error:
        raise TrajectoryError(f"unreadable trajectory file ({error})", source=str(path)) from error
    first = next((line for line in lines if line.strip() and not line.lstrip().startswith("#")), None)
    if first is None:
        raise TrajectoryError("no poses in the file", source=str(path))
    n_columns = len(first.replace(",", " ").split())
    if n_columns not in (8, 12):
        raise TrajectoryError(
            f"first pose line has {n_columns} columns: neither TUM (8) nor KITTI (12)", source=str(path)
        )
    return read_tum(path) if n_columns == 8 else read_kitti_poses(path)


def write_tum(path: str | Path, trajectory: Trajectory) -> None:
    """Write ``timestamp x y z qx qy qz qw`` lines; poses without timestamps get their index as time."""
    times = trajectory.timestamps
    if times is None:
        times = np.arange(len(trajectory), dtype=np.float64)
    rows = [
        np.concatenate([[t], pose[:3, 3], quaternion_xyzw(pose)])
        for t, pose in zip(times, trajectory.poses, strict=True)
    ]
    np.savetxt(path, np.asarray(rows).reshape(-1, 8), fmt="%.9f", header="timestamp x y z qx qy qz qw")


def check_trajectory_fits_cloud(
    trajectory: Trajectory, cloud: PointCloud, margin_m: float = DEFAULT_FIT_MARGIN_M
) -> None:
    """TrajectoryError when a position lies outside the cloud's bounding box grown by ``margin_m``."""
    check_trajectory_fits_extent(
        trajectory, cloud.xyz.min(axis=0), cloud.xyz.max(axis=0), margin_m, cloud.source
    )


def check_trajectory_fits_extent(
    trajectory: Trajectory,
    low: np.ndarray,
    high: np.ndarray,
    margin_m: float = DEFAULT_FIT_MARGIN_M,
    cloud_source: str | None = None,
) -> None:
    """check_trajectory_fits_cloud against a cloud's (min, max) corners (point_cloud_extent)."""
    if len(trajectory) == 0:
        raise TrajectoryError("the trajectory is empty", source=trajectory.source or None)
    low = np.asarray(low, np.float64) - margin_m
    high = np.asarray(high, np.float64) + margin_m
    positions = trajectory.positions
    outside = np.flatnonzero(((positions < low) | (positions > high)).any(axis=1))
    if outside.size:
        i = outside[0]
        distance = np.linalg.norm(np.maximum(low - positions[i], 0) + np.maximum(positions[i] - high, 0))
        raise TrajectoryError(
            f"{outside.size} of {len(trajectory)} poses lie outside the cloud's extent "
            f"(bounding box {np.round(low + margin_m, 2).tolist()}..{np.round(high - margin_m, 2).tolist()} "
            f"+ {margin_m} m); pose {i} at {np.round(positions[i], 2).tolist()} "
            f"is {distance:.1f} m beyond it",
            source=trajectory.source or cloud_source or None,
        )
