"""Trajectory readers: round trips against known poses and malformed-line errors with line numbers."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from app.errors import TrajectoryError
from app.geometry import make_pose
from app.io.trajectory import (
    check_trajectory_fits_cloud,
    read_kitti_poses,
    read_trajectory,
    read_tum,
    write_tum,
)
from app.io.types import PointCloud, Trajectory


@pytest.fixture(scope="module")
def trajectory() -> Trajectory:
    rotations = Rotation.from_euler("zyx", [[0.1 * i, 0.02 * i, -0.01 * i] for i in range(5)]).as_matrix()
    poses = np.stack([make_pose(r, [i, 0.5 * i, 1.7]) for i, r in enumerate(rotations)])
    return Trajectory(poses, np.arange(5) * 0.1)


def test_tum_round_trip(tmp_path, trajectory):
    write_tum(tmp_path / "traj.txt", trajectory)
    for back in (read_tum(tmp_path / "traj.txt"), read_trajectory(tmp_path / "traj.txt")):
        np.testing.assert_allclose(back.poses, trajectory.poses, atol=1e-8)
        np.testing.assert_allclose(back.timestamps, trajectory.timestamps)


def test_tum_hand_written_line(tmp_path):
    # 90° about z: q = (0, 0, sin 45°, cos 45°).
    (tmp_path / "t.txt").write_text("# comment\n\n1.5 1 2 3 0 0 0.7071068 0.7071068\n")
    back = read_tum(tmp_path / "t.txt")
    np.testing.assert_allclose(back.poses[0, :3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-6)
    np.testing.assert_allclose(back.positions[0], [1, 2, 3])
    assert back.timestamps[0] == 1.5


def test_kitti_round_trip(tmp_path, trajectory):
    np.savetxt(tmp_path / "poses.txt", trajectory.poses[:, :3, :].reshape(-1, 12))
    for back in (read_kitti_poses(tmp_path / "poses.txt"), read_trajectory(tmp_path / "poses.txt")):
        np.testing.assert_allclose(back.poses, trajectory.poses, atol=1e-12)
        assert back.timestamps is None


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("0 1 2 3 0 0 0 1\n1 2 3 0 0 0 1\n", r"line 2: expected 8 columns, got 7"),
        ("0 1 2 3 0 0 0 1\n# c\n1 x 3 4 0 0 0 1\n", r"line 3: not a number"),
        ("0 1 2 3 0 0 0 2\n", r"line 1: quaternion norm 2\.000000 is not 1"),
        ("0 1 2 nan 0 0 0 1\n", r"line 1: NaN/Inf"),
        ("# only a comment\n", r"no poses"),
        (
            "0 1 2 3 0 0 0 1\n0.5 1 2 3 0 0 0 1\n\n0.2 1 2 3 0 0 0 1\n",
            r"line 4: timestamp 0\.2 does not increase on the previous pose's 0\.5 \(line 2\)",
        ),
        ("1 1 2 3 0 0 0 1\n1 1 2 3 0 0 0 1\n", r"line 2: timestamp 1 does not increase"),
    ],
)
def test_bad_tum_lines(tmp_path, content, message):
    (tmp_path / "bad.txt").write_text(content)
    with pytest.raises(TrajectoryError, match=r"bad\.txt: " + message):
        read_tum(tmp_path / "bad.txt")


@pytest.mark.parametrize(
    ("row", "message"),
    [
        ("1 0 0 0 0 1 0 0 0 0 1\n", r"line 2: expected 12 columns, got 11"),
        ("2 0 0 0 0 1 0 0 0 0 1 0\n", r"line 2: rotation is not orthonormal"),
        ("-1 0 0 0 0 1 0 0 0 0 1 0\n", r"line 2: rotation is not orthonormal .*det = -1"),
    ],
)
def test_bad_kitti_lines(tmp_path, row, message):
    (tmp_path / "bad.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n" + row)
    with pytest.raises(TrajectoryError, match=r"bad\.txt: " + message):
        read_kitti_poses(tmp_path / "bad.txt")


def test_auto_format_rejects_other_column_counts(tmp_path):
    (tmp_path / "bad.txt").write_text("1 2 3\n")
    with pytest.raises(TrajectoryError, match="neither TUM"):
        read_trajectory(tmp_path / "bad.txt")


def test_trajectory_fits_cloud(trajectory):
    grid = np.stack(np.meshgrid(np.arange(-5, 10.0), np.arange(-5, 10.0), [0.0]), axis=-1).reshape(-1, 3)
    cloud = PointCloud(grid, np.ones(len(grid), np.float32), source="map.pcd")
    check_trajectory_fits_cloud(trajectory, cloud)  # positions (0..4, 0..2, 1.7) inside the box
    shifted = Trajectory(trajectory.poses.copy(), source="traj.txt")
    shifted.poses[:, 0, 3] += 100.0  # e.g. a trajectory in another frame
    with pytest.raises(TrajectoryError, match=r"traj\.txt: 5 of 5 poses lie outside the cloud's extent"):
        check_trajectory_fits_cloud(shifted, cloud)
    with pytest.raises(TrajectoryError, match="outside"):
        check_trajectory_fits_cloud(trajectory, cloud, margin_m=0.5)  # z = 1.7 above the flat map + 0.5
