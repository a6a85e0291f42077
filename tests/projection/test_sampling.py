"""Arc-length pose sampling on constructed trajectories with known answers."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from app.errors import TrajectoryError
from app.geometry import make_pose, rotation_angle_deg
from app.io.types import Trajectory
from app.projection import sample_poses_by_distance


def yaw_pose(yaw_deg, position):
    return make_pose(Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix(), position)


def test_samples_every_metre_with_linear_position_and_slerped_rotation():
    # Unevenly spaced poses along x at s = 0, 2, 10 m, yaw 0, 18, 90 deg: yaw grows 9 deg per metre.
    trajectory = Trajectory(
        np.stack([yaw_pose(0, [0, 0, 0]), yaw_pose(18, [2, 0, 0]), yaw_pose(90, [10, 0, 0])])
    )
    poses = sample_poses_by_distance(trajectory, 1.0)
    assert poses.shape == (11, 4, 4)
    np.testing.assert_allclose(
        poses[:, :3, 3], np.stack([np.arange(11.0), np.zeros(11), np.zeros(11)], axis=1)
    )
    for s, pose in enumerate(poses):
        assert rotation_angle_deg(pose[:3, :3], yaw_pose(9 * s, [0, 0, 0])[:3, :3]) == pytest.approx(
            0, abs=1e-4
        )
    np.testing.assert_allclose(poses[:, 3], np.tile([0, 0, 0, 1.0], (11, 1)))


def test_arc_length_follows_a_bent_path_and_stops_before_the_end():
    # An L-shaped path: 3 m along x then 2.5 m along y. Samples at 0, 2, 4 m of arc length.
    trajectory = Trajectory(
        np.stack([yaw_pose(0, [0, 0, 0]), yaw_pose(0, [3, 0, 0]), yaw_pose(90, [3, 2.5, 0])])
    )
    poses = sample_poses_by_distance(trajectory, 2.0)
    np.testing.assert_allclose(poses[:, :3, 3], [[0, 0, 0], [2, 0, 0], [3, 1, 0]], atol=1e-12)
    # Halfway (1 m of 2.5 m) through the turning segment: 0.4 * 90 deg.
    assert rotation_angle_deg(poses[2, :3, :3], yaw_pose(36, [0, 0, 0])[:3, :3]) == pytest.approx(0, abs=1e-4)


def test_stationary_poses_are_skipped():
    trajectory = Trajectory(
        np.stack([yaw_pose(0, [0, 0, 0]), yaw_pose(0, [0, 0, 0]), yaw_pose(0, [4, 0, 0])])
    )
    poses = sample_poses_by_distance(trajectory, 1.0)
    np.testing.assert_allclose(poses[:, 0, 3], [0, 1, 2, 3, 4])
    still = Trajectory(np.stack([yaw_pose(10, [1, 2, 3])] * 3))
    np.testing.assert_allclose(sample_poses_by_distance(still, 1.0), still.poses[:1])


def test_bad_trajectories_are_typed_errors():
    with pytest.raises(TrajectoryError):
        sample_poses_by_distance(Trajectory(np.zeros((0, 4, 4)), source="t.txt"))
    bad = np.stack([np.eye(4), np.eye(4)])
    bad[1, 0, 3] = np.nan
    with pytest.raises(TrajectoryError, match="NaN"):
        sample_poses_by_distance(Trajectory(bad, source="t.txt"))
    with pytest.raises(TrajectoryError, match="interval"):
        sample_poses_by_distance(Trajectory(np.stack([np.eye(4)] * 2)), 0.0)
