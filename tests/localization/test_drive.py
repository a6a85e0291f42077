"""A drive's labels: which answers are confident, and poses carried along the odometry (known poses).

localize_drive itself runs end to end through the service in tests/api/test_adaptation.py."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from app.geometry import invert_pose
from app.localization.drive import DriveLabels, carry_by_odometry, confident_answers
from app.types import Reason, RelocalizationResult, Status


def _drive(n: int = 8, step_m: float = 3.0) -> np.ndarray:
    """T_map_camera along a gently turning street, one every step_m."""
    poses = []
    for k in range(n):
        pose = np.eye(4)
        pose[:3, :3] = Rotation.from_euler("z", 4.0 * k, degrees=True).as_matrix()
        pose[:3, 3] = [step_m * k, 0.3 * k**1.5, 1.7]
        poses.append(pose)
    return np.stack(poses)


def _odometry(truth: np.ndarray) -> np.ndarray:
    T_odom_map = np.eye(4)
    T_odom_map[:3, :3] = Rotation.from_euler("xyz", [3.0, -2.0, 70.0], degrees=True).as_matrix()
    T_odom_map[:3, 3] = [-40.0, 12.0, 5.0]
    return T_odom_map @ truth


def test_confident_answers_keep_localized_answers_with_enough_inliers():
    truth = _drive(4)
    results = [
        RelocalizationResult(Status.localized, T_map_camera=truth[0], inliers=200),
        RelocalizationResult(Status.localized, T_map_camera=truth[1], inliers=149),
        RelocalizationResult(Status.not_localized, reason=Reason.too_few_inliers, inliers=400),
        RelocalizationResult(Status.localized, T_map_camera=truth[3], inliers=150),
    ]
    labels = confident_answers(results, min_inliers=150)
    assert labels.indices == (0, 3) and labels.inliers == (200, 150) and labels.n_images == 4
    np.testing.assert_array_equal(labels.poses, truth[[0, 3]])
    assert confident_answers(results, min_inliers=1000).indices == ()
    assert confident_answers(results, min_inliers=1000).poses.shape == (0, 4, 4)


def test_odometry_carries_a_label_to_its_neighbours_within_reach():
    truth = _drive(8, step_m=3.0)
    odometry = _odometry(truth)  # exact relative motion, in a frame far from the map's
    labels = DriveLabels((2, 6), truth[[2, 6]], (300, 180), n_images=8, min_inliers=150)
    carried = carry_by_odometry(labels, odometry, reach_m=4.0)
    # 1 and 3 are one step from 2; 5 and 7 one step from 6; 0 and 4 are 6 m and 6 m away: left out.
    assert carried.indices == (1, 2, 3, 5, 6, 7)
    assert carried.carried_from == (2, None, 2, 6, None, 6)
    assert carried.inliers == (0, 300, 0, 0, 180, 0)
    for k, pose in zip(carried.indices, carried.poses, strict=True):
        np.testing.assert_allclose(invert_pose(pose) @ truth[k], np.eye(4), atol=1e-9)
    # Further reach takes every image, each from its nearest label along the drive (4: two steps from each
    # label, and the steps grow along the street, so 2 is nearer).
    everything = carry_by_odometry(labels, odometry, reach_m=100.0)
    assert everything.indices == tuple(range(8))
    assert everything.carried_from == (2, 2, None, 2, 2, 6, None, 6)
    assert everything.summary()["carried_from"] == [2, 2, None, 2, 2, 6, None, 6]
    assert carry_by_odometry(labels, odometry, reach_m=0.0) is labels


def test_carried_poses_drift_with_the_odometry_and_no_more():
    """Odometry 1 % off in scale: a label carried one 3 m step is ~3 cm off, the anchors stay exact."""
    truth = _drive(5, step_m=3.0)
    odometry = _odometry(truth)
    odometry[:, :3, 3] *= 1.01
    labels = DriveLabels((2,), truth[[2]], (250,), n_images=5, min_inliers=150)
    carried = carry_by_odometry(labels, odometry, reach_m=7.0)
    rows = zip(carried.indices, carried.poses, strict=True)
    errors = {k: float(np.linalg.norm(p[:3, 3] - truth[k][:3, 3])) for k, p in rows}
    assert errors[2] == 0.0
    assert 0.02 < errors[1] < 0.04 and 0.02 < errors[3] < 0.04, errors
    assert 0.05 < errors[0] < 0.08 and 0.05 < errors[4] < 0.08, errors
