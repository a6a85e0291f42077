"""Point-cloud readers against files written by the libraries themselves or by hand."""

from __future__ import annotations

import laspy
import numpy as np
import pytest
from plyfile import PlyData, PlyElement

from app.errors import PointCloudError
from app.io.pointcloud import point_cloud_extent, read_point_cloud, validate_point_cloud, write_pcd
from app.io.types import PointCloud


@pytest.fixture(scope="module")
def cloud() -> PointCloud:
    rng = np.random.default_rng(0)
    xyz = rng.uniform(-50, 50, size=(200, 3))
    intensity = rng.uniform(0, 1, size=200).astype(np.float32)
    return PointCloud(xyz, intensity, ring=(np.arange(200) % 64).astype(np.int16))


@pytest.mark.parametrize("encoding", ["ascii", "binary", "binary_compressed"])
def test_pcd_round_trip(tmp_path, cloud, encoding):
    path = tmp_path / f"cloud_{encoding}.pcd"
    write_pcd(path, cloud, encoding=encoding)
    assert f"DATA {encoding}" in path.read_bytes()[:400].decode("ascii", "replace")
    back = read_point_cloud(path)
    np.testing.assert_allclose(back.xyz, cloud.xyz, atol=1e-8)
    np.testing.assert_allclose(back.intensity, cloud.intensity, atol=1e-6)
    np.testing.assert_array_equal(back.ring, cloud.ring)


@pytest.mark.parametrize("field", ["intensity", "reflectance", "reflectivity", "i"])
def test_hand_written_ascii_pcd_with_intensity_alias(tmp_path, field):
    path = tmp_path / "hand.pcd"
    path.write_text(
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
        f"FIELDS x y z {field}\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
        "WIDTH 3\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 3\nDATA ascii\n"
        "1 2 3 0.5\n4 5 6 0.25\n-1 -2 -3 7\n"
    )
    back = read_point_cloud(path)
    np.testing.assert_allclose(back.xyz, [[1, 2, 3], [4, 5, 6], [-1, -2, -3]])
    np.testing.assert_allclose(back.intensity, [0.5, 0.25, 7])


def test_pcd_without_intensity_is_rejected(tmp_path):
    path = tmp_path / "xyz_only.pcd"
    path.write_text(
        "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
        "WIDTH 2\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2\nDATA ascii\n1 2 3\n4 5 6\n"
    )
    with pytest.raises(PointCloudError, match=r"xyz_only\.pcd.*no intensity field"):
        read_point_cloud(path)


def test_truncated_binary_pcd_is_rejected(tmp_path, cloud):
    path = tmp_path / "truncated.pcd"
    write_pcd(path, cloud, encoding="binary")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) - 500])
    with pytest.raises(PointCloudError, match=r"truncated\.pcd"):
        read_point_cloud(path)


def test_garbage_pcd_is_rejected(tmp_path):
    path = tmp_path / "garbage.pcd"
    path.write_bytes(b"\x00\x01 not a pcd header at all\n")
    with pytest.raises(PointCloudError, match=r"garbage\.pcd: unreadable"):
        read_point_cloud(path)


@pytest.mark.parametrize("text", [True, False])
def test_ply_ascii_and_binary(tmp_path, cloud, text):
    vertices = np.empty(len(cloud), dtype=[("x", "f8"), ("y", "f8"), ("z", "f8"), ("intensity", "f4")])
    for i, axis in enumerate("xyz"):
        vertices[axis] = cloud.xyz[:, i]
    vertices["intensity"] = cloud.intensity
    path = tmp_path / "cloud.ply"
    PlyData([PlyElement.describe(vertices, "vertex")], text=text).write(str(path))
    if text:
        assert b"format ascii" in path.read_bytes()[:100]
    back = read_point_cloud(path)
    np.testing.assert_allclose(back.xyz, cloud.xyz, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(back.intensity, cloud.intensity, rtol=1e-6)


def test_hand_written_ascii_ply_missing_intensity(tmp_path):
    path = tmp_path / "no_intensity.ply"
    path.write_text(
        "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
        "end_header\n0 0 0\n1 1 1\n"
    )
    with pytest.raises(PointCloudError, match=r"no_intensity\.ply.*no intensity field"):
        read_point_cloud(path)


@pytest.mark.parametrize("suffix", [".las", ".laz"])
def test_las_and_laz(tmp_path, cloud, suffix):
    las = laspy.create(point_format=3, file_version="1.2")
    las.header.scales = np.array([0.001, 0.001, 0.001])
    las.header.offsets = np.array([0.0, 0.0, 0.0])
    las.x, las.y, las.z = cloud.xyz[:, 0], cloud.xyz[:, 1], cloud.xyz[:, 2]
    counts = np.round(cloud.intensity * 65535).astype(np.uint16)
    las.intensity = counts
    path = tmp_path / f"cloud{suffix}"
    las.write(str(path))
    back = read_point_cloud(path)
    np.testing.assert_allclose(back.xyz, cloud.xyz, atol=1e-3)  # LAS stores integers at 1 mm scale
    np.testing.assert_array_equal(back.intensity, counts.astype(np.float32))


def test_kitti_bin(tmp_path, cloud):
    rows = np.column_stack([cloud.xyz, cloud.intensity]).astype(np.float32)
    path = tmp_path / "000000.bin"
    rows.tofile(path)
    back = read_point_cloud(path)
    np.testing.assert_allclose(back.xyz, rows[:, :3])
    np.testing.assert_array_equal(back.intensity, rows[:, 3])


def test_kitti_bin_with_partial_row_is_rejected(tmp_path):
    path = tmp_path / "short.bin"
    np.arange(10, dtype=np.float32).tofile(path)  # 2.5 rows
    with pytest.raises(PointCloudError, match=r"short\.bin.*not a whole number"):
        read_point_cloud(path)


def test_npy_and_npz(tmp_path, cloud):
    rows = np.column_stack([cloud.xyz, cloud.intensity])
    np.save(tmp_path / "cloud.npy", rows)
    np.savez(tmp_path / "cloud.npz", points=rows)
    np.savez(tmp_path / "split.npz", xyz=cloud.xyz, intensity=cloud.intensity, ring=cloud.ring)
    for name in ("cloud.npy", "cloud.npz", "split.npz"):
        back = read_point_cloud(tmp_path / name)
        np.testing.assert_allclose(back.xyz, cloud.xyz)
        np.testing.assert_allclose(back.intensity, cloud.intensity, rtol=1e-6)
    np.testing.assert_array_equal(read_point_cloud(tmp_path / "split.npz").ring, cloud.ring)


def test_npy_with_wrong_shape_is_rejected(tmp_path):
    np.save(tmp_path / "three_columns.npy", np.zeros((5, 3)))
    with pytest.raises(PointCloudError, match=r"three_columns\.npy.*N×4"):
        read_point_cloud(tmp_path / "three_columns.npy")


def test_nan_coordinates_are_rejected(tmp_path, cloud):
    rows = np.column_stack([cloud.xyz, cloud.intensity])
    rows[7, 1] = np.nan
    rows[9, 0] = np.inf
    np.save(tmp_path / "nan.npy", rows)
    with pytest.raises(
        PointCloudError, match=r"nan\.npy: 2 point\(s\) have NaN/Inf coordinates \(first at index 7\)"
    ):
        read_point_cloud(tmp_path / "nan.npy")


def test_nan_intensity_is_rejected(tmp_path, cloud):
    bad = PointCloud(cloud.xyz, np.where(np.arange(len(cloud)) == 3, np.nan, cloud.intensity))
    write_pcd(tmp_path / "nan_i.pcd", bad)
    with pytest.raises(PointCloudError, match=r"nan_i\.pcd.*NaN/Inf intensities"):
        read_point_cloud(tmp_path / "nan_i.pcd")


def test_empty_cloud_is_rejected(tmp_path):
    np.zeros((0, 4), dtype=np.float32).tofile(tmp_path / "empty.bin")
    with pytest.raises(PointCloudError, match=r"empty\.bin: the cloud is empty"):
        read_point_cloud(tmp_path / "empty.bin")


def test_missing_file_and_unknown_format(tmp_path):
    with pytest.raises(PointCloudError, match="file not found"):
        read_point_cloud(tmp_path / "absent.pcd")
    (tmp_path / "cloud.xyz").write_text("1 2 3\n")
    with pytest.raises(PointCloudError, match="unsupported point-cloud format"):
        read_point_cloud(tmp_path / "cloud.xyz")


def test_validate_rejects_mismatched_shapes():
    with pytest.raises(PointCloudError, match=r"upload: intensity must be \(3,\)"):
        validate_point_cloud(PointCloud(np.zeros((3, 3)), np.zeros(2, np.float32)), "upload")
    with pytest.raises(PointCloudError, match=r"upload: coordinates must be \(N, 3\)"):
        validate_point_cloud(PointCloud(np.zeros((3, 2)), np.zeros(3, np.float32)), "upload")
    with pytest.raises(PointCloudError, match=r"upload: scan_id must be"):
        validate_point_cloud(
            PointCloud(np.zeros((3, 3)), np.zeros(3, np.float32), scan_id=np.zeros(4, np.int32)), "upload"
        )


def test_point_cloud_extent_is_the_clouds_bounding_box_in_every_format(tmp_path, cloud):
    """LAS from its header, .bin / .npy memory-mapped, the others read: the same min / max corners as the
    cloud (LAS to its 1 mm scale); empty, non-finite and malformed files raise PointCloudError."""
    rows = np.column_stack([cloud.xyz, cloud.intensity]).astype(np.float32)
    rows.tofile(tmp_path / "c.bin")
    np.save(tmp_path / "c.npy", rows)
    write_pcd(tmp_path / "c.pcd", PointCloud(rows[:, :3].astype(np.float64), rows[:, 3]))
    las = laspy.create(point_format=3, file_version="1.2")
    las.header.scales, las.header.offsets = np.array([0.001] * 3), np.zeros(3)
    las.x, las.y, las.z = rows[:, 0], rows[:, 1], rows[:, 2]
    las.intensity = np.round(rows[:, 3] * 65535).astype(np.uint16)
    las.write(str(tmp_path / "c.las"))
    low, high = rows[:, :3].min(axis=0), rows[:, :3].max(axis=0)
    for name in ("c.bin", "c.npy", "c.pcd", "c.las"):
        got_low, got_high = point_cloud_extent(tmp_path / name)
        np.testing.assert_allclose(got_low, low, atol=1.1e-3, err_msg=name)
        np.testing.assert_allclose(got_high, high, atol=1.1e-3, err_msg=name)
    np.save(tmp_path / "nan.npy", np.full((5, 4), np.nan, np.float32))
    np.save(tmp_path / "empty.npy", np.zeros((0, 4), np.float32))
    np.save(tmp_path / "wide.npy", np.zeros((5, 5), np.float32))
    np.arange(10, dtype=np.float32).tofile(tmp_path / "short.bin")
    (tmp_path / "junk.npy").write_bytes(b"not an array")
    for name, words in (
        ("nan.npy", "non-finite"),
        ("empty.npy", "empty"),
        ("wide.npy", "N×4"),
        ("short.bin", "whole number"),
        ("junk.npy", "unreadable"),
    ):
        with pytest.raises(PointCloudError, match=words):
            point_cloud_extent(tmp_path / name)
