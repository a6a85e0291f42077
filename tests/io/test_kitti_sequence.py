"""KITTI sequence reader and map build against the real kitti-odom04 data and its derived/ files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from app.config import MapBuildConfig
from app.errors import SequenceError
from app.geometry import invert_pose, transform_points
from app.io.kitti import KittiSequence, parse_frames

DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "kitti-odom04"
needs_data = pytest.mark.skipif(
    not (DATA / "calib.txt").exists(), reason=f"KITTI sample not present at {DATA} (real-data test)"
)


def _derived_poses(name: str) -> np.ndarray:
    rows = np.loadtxt(DATA / "derived" / name).reshape(-1, 3, 4)
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3] = rows
    return poses


@pytest.fixture(scope="module")
def sequence() -> KittiSequence:
    return KittiSequence(DATA)


def test_parse_frames():
    assert list(parse_frames("0:51:2")) == list(range(0, 51, 2))
    assert list(parse_frames(":5")) == [0, 1, 2, 3, 4]
    assert parse_frames("3, 7,9") == [3, 7, 9]
    assert parse_frames("12") == [12]
    for bad in ("a:b", "0:10:0", "5:", "", "-1", "1:2:3:4"):
        with pytest.raises(SequenceError, match="--frames"):
            parse_frames(bad)


def test_incomplete_sequence_is_rejected(tmp_path):
    with pytest.raises(SequenceError, match="not found"):
        KittiSequence(tmp_path / "absent")
    (tmp_path / "velodyne").mkdir()
    (tmp_path / "poses.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(SequenceError, match="missing calib.txt"):
        KittiSequence(tmp_path)
    (tmp_path / "calib.txt").write_text("P0: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(SequenceError, match=r"calib\.txt: missing P1, P2, P3, Tr"):
        KittiSequence(tmp_path)


@needs_data
def test_frames_and_paths(sequence):
    assert sequence.frames == list(range(51))
    assert sequence.scan_path(7).name == "000007.bin" and sequence.scan_path(7).exists()
    assert sequence.image_path(7, "cam2") == DATA / "image_2" / "000007.png"
    assert sequence.times.shape == (51,) and sequence.times[1] == pytest.approx(0.1041284)
    with pytest.raises(SequenceError, match="frame 51 is not available"):
        sequence.scan_path(51)
    with pytest.raises(SequenceError, match="unknown camera"):
        sequence.image_path(0, 5)


@needs_data
def test_poses_and_calibration_match_derived_files(sequence):
    velo, cam0, cam2 = (_derived_poses(n) for n in ("poses_velo.txt", "poses_cam0.txt", "poses_cam2.txt"))
    for i in sequence.frames:
        np.testing.assert_allclose(sequence.T_world_lidar(i), velo[i], atol=1e-7)
        np.testing.assert_allclose(sequence.T_world_camera(i, 0), cam0[i], atol=1e-7)
        np.testing.assert_allclose(sequence.T_world_camera(i, 2), cam2[i], atol=1e-7)
    camera = sequence.camera_intrinsics(2)
    np.testing.assert_allclose(camera.K, np.loadtxt(DATA / "derived" / "K_cam2.txt"))
    assert (camera.width, camera.height) == (1226, 370)
    T_cam2_velo = invert_pose(sequence.T_world_camera(10, 2)) @ sequence.T_world_lidar(10)
    np.testing.assert_allclose(T_cam2_velo, np.loadtxt(DATA / "derived" / "T_cam2_velo.txt"), atol=1e-6)
    # LiDAR z is "up": opposite to the camera's y (down) axis in the world frame.
    up = sequence.T_world_lidar(0)[:3, 2]
    assert up @ sequence.poses_cam0[0][:3, 1] < -0.99


@needs_data
def test_scan_rings(sequence):
    scan = sequence.read_scan(0)
    assert len(scan) > 100_000
    assert set(np.unique(scan.ring)) == set(range(64))
    elevation = np.degrees(np.arctan2(scan.xyz[:, 2], np.hypot(scan.xyz[:, 0], scan.xyz[:, 1])))
    medians = np.array([np.median(elevation[scan.ring == r]) for r in range(64)])
    assert np.all(np.diff(medians) < 0)  # ring 0 on top, one laser after the other downwards
    assert medians[0] == pytest.approx(2.0, abs=0.5) and medians[-1] == pytest.approx(-24.0, abs=1.0)


@needs_data
def test_map_from_three_frames_explains_a_held_out_scan(sequence):
    config = MapBuildConfig(static_min_scans=2)
    cloud, trajectory = sequence.build_map([20, 22, 24], config)
    assert cloud.scan_id is not None and set(np.unique(cloud.scan_id)) <= {0, 1, 2}
    np.testing.assert_allclose(trajectory.poses[1], sequence.T_world_lidar(22))
    np.testing.assert_allclose(trajectory.timestamps, sequence.times[[20, 22, 24]])
    held_out = sequence.read_scan(21)
    near = np.linalg.norm(held_out.xyz, axis=1) < 30  # where the three scans overlap densely
    world = transform_points(sequence.T_world_lidar(21), held_out.xyz[near])
    distance, _ = cKDTree(cloud.xyz).query(world, workers=2)
    assert np.median(distance) < 0.1
    # The same scan 0.5 m higher does not fit (ground points float above the road): the check has teeth.
    lifted = world + 0.5 * sequence.T_world_lidar(21)[:3, 2]
    assert np.median(cKDTree(cloud.xyz).query(lifted, workers=2)[0]) > 0.2
