"""The projection CLI commands on a synthetic cloud file and (when present) the real KITTI sequence."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from app.cli import app
from app.io.pointcloud import read_point_cloud, write_pcd
from app.io.trajectory import write_tum
from app.io.types import Trajectory
from app.projection.hec import directions_to_panorama_pixels, panorama_pixels_to_directions

KITTI = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "kitti-odom04"
runner = CliRunner()


def street_files(tmp_path, cloud, positions):
    poses = np.tile(np.eye(4), (len(positions), 1, 1))
    poses[:, :3, 3] = positions
    write_pcd(tmp_path / "street.pcd", cloud)
    write_tum(tmp_path / "street.tum", Trajectory(poses, np.arange(len(poses), dtype=float)))
    return tmp_path / "street.pcd", tmp_path / "street.tum"


def test_project_writes_panoramas_and_index_arrays(tmp_path, street_cloud):
    cloud_file, trajectory_file = street_files(tmp_path, street_cloud, [[-3, 0, 0], [3, 0, 0]])
    out = tmp_path / "out"
    result = runner.invoke(
        app,
        [
            "project",
            str(cloud_file),
            str(trajectory_file),
            "--out",
            str(out),
            "--face-px",
            "64",
            "--interval",
            "2.5",
        ],
    )
    assert result.exit_code == 0, result.output
    manifest = json.loads((out / "panoramas.json").read_text())
    assert manifest["panoramas"] == 3  # 0, 2.5, 5 m along a 6 m trajectory
    assert manifest["projection"]["face_px"] == 64
    image = cv2.imread(str(out / "pano_0001.png"), cv2.IMREAD_UNCHANGED)
    with np.load(out / "pano_0001.npz") as npz:
        arrays = dict(npz)
    assert image.shape == (64, 256) and image.dtype == np.uint8
    assert arrays["point_index"].shape == (64, 256) and arrays["point_index"].dtype == np.int32
    np.testing.assert_allclose(arrays["pose"][:3, 3], [-0.5, 0, 0])
    # The indices refer to the cloud file: a pixel's point, seen from the stored pose, is near that pixel.
    cloud = read_point_cloud(cloud_file)
    rows, cols = np.nonzero(arrays["point_index"] >= 0)
    local = cloud.xyz[arrays["point_index"][rows, cols]] - arrays["pose"][:3, 3]
    x, y, _ = directions_to_panorama_pixels(local, 64)
    assert np.median(np.hypot((x - cols + 128) % 256 - 128, y - rows)) < 1.0
    np.testing.assert_allclose(arrays["depth"][rows, cols], np.linalg.norm(local, axis=1), rtol=1e-4)


def test_project_rejects_a_trajectory_outside_the_cloud(tmp_path, street_cloud):
    cloud_file, trajectory_file = street_files(tmp_path, street_cloud, [[500, 0, 0], [501, 0, 0]])
    result = runner.invoke(
        app, ["project", str(cloud_file), str(trajectory_file), "--out", str(tmp_path / "o")]
    )
    assert result.exit_code == 2
    assert "outside the cloud's extent" in result.output


def test_project_names_an_unreadable_cloud(tmp_path):
    (tmp_path / "bad.pcd").write_text("not a point cloud\n")
    (tmp_path / "t.tum").write_text("0 0 0 0 0 0 0 1\n")
    result = runner.invoke(app, ["project", str(tmp_path / "bad.pcd"), str(tmp_path / "t.tum"), "--out", "o"])
    assert result.exit_code == 2
    assert "bad.pcd" in result.output


@pytest.mark.skipif(not KITTI.is_dir(), reason="real data ../shared/data/kitti-odom04 not present")
def test_project_kitti_on_three_scans(tmp_path):
    out = tmp_path / "kitti"
    result = runner.invoke(
        app,
        [
            "project-kitti",
            str(KITTI),
            "--frames",
            "0:3",
            "--out",
            str(out),
            "--face-px",
            "96",
            "--limit",
            "1",
        ],
    )
    assert result.exit_code == 0, result.output
    assert (out / "cloud.pcd").is_file() and (out / "pano_0000.png").is_file()
    with np.load(out / "pano_0000.npz") as npz:
        arrays = dict(npz)
    valid = arrays["point_index"] >= 0
    # Elevation of each row (at the face centres): the HDL-64E sees from -24.8 to +2 deg, so the band from
    # -15 to -5 deg (the road 6-20 m around the car) is mostly covered and rows above +10 deg are empty.
    rows = np.arange(96, dtype=float)
    elevation = np.degrees(np.arcsin(panorama_pixels_to_directions(np.full(96, 47.5), rows, 96)[:, 2]))
    band = (elevation > -15) & (elevation < -5)
    assert valid[band].mean() > 0.8
    assert valid[elevation > 10].mean() < 0.1
    assert arrays["point_index"].max() < len(read_point_cloud(out / "cloud.pcd"))
