"""De-skewing a sweep recorded by a moving sensor, against a constructed sweep with known capture times."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.linalg import expm
from scipy.spatial import cKDTree

from app.errors import PointCloudError
from app.geometry import invert_pose, transform_points
from app.io.deskew import SWEEP_S, deskew_scan, point_time_offsets_s, sensor_twist
from app.io.kitti import KittiSequence
from app.io.types import PointCloud

RAW = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "kitti-raw0005"

OMEGA = np.array([0.01, -0.02, 0.35])  # rad/s, mostly yaw (a turn)
VELOCITY = np.array([9.0, 0.3, 0.05])  # m/s, forward


def _motion(t: float) -> np.ndarray:
    """T_ref_sensor(t): constant body twist, exact SE(3) exponential."""
    twist = np.zeros((4, 4))
    twist[:3, :3] = np.array([[0, -OMEGA[2], OMEGA[1]], [OMEGA[2], 0, -OMEGA[0]], [-OMEGA[1], OMEGA[0], 0]])
    twist[:3, 3] = VELOCITY
    return expm(twist * t)


def _moving_sweep(n: int = 4000) -> tuple[PointCloud, np.ndarray]:
    """A clockwise sweep (azimuth +180 -> -180 deg over 0.1 s, ahead at t = 0) of a moving sensor; returns
    the raw scan (each point in the sensor frame of its own capture time) and the true points in the frame
    at t=0."""
    rng = np.random.default_rng(3)
    times = np.linspace(-SWEEP_S / 2, SWEEP_S / 2, n, endpoint=False)
    azimuth = -2 * np.pi * times / SWEEP_S
    elevation = rng.uniform(-0.4, 0.03, n)
    ranges = rng.uniform(5.0, 40.0, n)
    local = ranges[:, None] * np.stack(
        [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)], axis=1
    )
    truth = np.stack([transform_points(_motion(t), p[None])[0] for t, p in zip(times, local, strict=True)])
    return PointCloud(local, np.ones(n, np.float32), source="constructed sweep"), truth


def test_time_offsets_follow_a_clockwise_sweep_ahead_at_zero():
    xyz = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0], [-1.0, 1e-9, 0]])
    np.testing.assert_allclose(point_time_offsets_s(xyz), [0.0, -0.025, 0.025, -0.05], atol=1e-9)


def test_deskew_with_the_true_twist_puts_points_back_in_the_reference_frame():
    scan, truth = _moving_sweep()
    before = np.linalg.norm(scan.xyz - truth, axis=1)
    fixed = deskew_scan(scan, np.concatenate([OMEGA, VELOCITY]))
    after = np.linalg.norm(fixed.xyz - truth, axis=1)
    assert before.max() > 0.3  # the smear is real: ~0.45 m at the sweep's ends
    assert after.max() < 0.01 and np.median(after) < 0.003
    assert fixed.motion_compensated and not scan.motion_compensated


def test_twist_from_neighbouring_poses_and_never_twice():
    times = np.array([0.0, 0.4, 0.8, 1.2])
    start = np.eye(4)
    start[:3, 3] = [5.0, -2.0, 1.0]
    poses = np.stack([start @ _motion(t) for t in times])
    twist = sensor_twist(poses, times, 1)
    np.testing.assert_allclose(twist[:3], OMEGA, atol=1e-3)
    np.testing.assert_allclose(twist[3:], VELOCITY, rtol=0.03, atol=0.05)  # chord of a 0.28 rad arc
    scan, truth = _moving_sweep()
    fixed = deskew_scan(scan, twist)
    assert np.linalg.norm(fixed.xyz - truth, axis=1).max() < 0.03
    with pytest.raises(PointCloudError, match="already motion compensated"):
        deskew_scan(fixed, twist)
    with pytest.raises(PointCloudError, match="do not increase"):
        sensor_twist(poses, np.zeros(4), 1)
    assert np.allclose(invert_pose(invert_pose(poses[2])), poses[2])


@pytest.mark.skipif(not (RAW / "calib.txt").exists(), reason=f"KITTI raw drive not present at {RAW}")
def test_deskewed_raw_scan_agrees_better_with_its_neighbours_at_the_sides():
    """Raw drive 0005: points beside the car (captured 25 ms from the pose's moment) move onto the
    neighbouring scans; the motion is ~4 m/s, so the side points move by ~0.1 m."""
    plain, deskewed = KittiSequence(RAW), KittiSequence(RAW, deskew=True)
    frame = 10
    raw, fixed = plain.read_scan(frame), deskewed.read_scan(frame)
    assert fixed.motion_compensated and len(fixed) == len(raw)
    moved = np.linalg.norm(fixed.xyz - raw.xyz, axis=1)
    side = np.abs(np.arctan2(raw.xyz[:, 1], raw.xyz[:, 0])) > np.radians(60)
    assert 0.03 < np.median(moved[side]) < 0.3
    assert np.median(moved[~side]) < np.median(moved[side])
    neighbours = [frame - 1, frame + 1]
    reference = np.concatenate(
        [transform_points(deskewed.T_world_lidar(i), deskewed.read_scan(i).xyz) for i in neighbours]
    )
    tree = cKDTree(reference, balanced_tree=False)
    near = np.linalg.norm(raw.xyz, axis=1) < 25
    plain_d = tree.query(transform_points(plain.T_world_lidar(frame), raw.xyz[near & side]))[0]
    fixed_d = tree.query(transform_points(plain.T_world_lidar(frame), fixed.xyz[near & side]))[0]
    assert np.median(fixed_d) < np.median(plain_d)
