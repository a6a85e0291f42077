"""Map-build steps on constructed clouds with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from app.config import MapBuildConfig
from app.errors import PointCloudError
from app.geometry import make_pose
from app.io.mapbuild import (
    build_map_from_scans,
    estimate_rings,
    normalize_ring_intensity,
    static_filter,
    voxel_downsample,
)
from app.io.types import PointCloud


def _sort_rows(xyz: np.ndarray, *columns: np.ndarray) -> list[np.ndarray]:
    order = np.lexsort(xyz.T[::-1])
    return [xyz[order]] + [c[order] for c in columns]


def test_voxel_downsample_averages_positions_and_intensity():
    xyz = np.array(
        [
            [0.1, 0.1, 0.1],  # voxel (0,0,0)
            [0.3, 0.5, 0.9],  # voxel (0,0,0)
            [1.5, 0.5, 0.5],  # voxel (1,0,0) alone
            [-0.5, -0.5, 0.5],  # voxel (-1,-1,0)
            [-0.1, -0.9, 0.1],  # voxel (-1,-1,0)
            [-0.3, -0.1, 0.3],  # voxel (-1,-1,0)
        ]
    )
    intensity = np.array([1, 3, 5, 0, 3, 6], dtype=np.float32)
    cloud = PointCloud(xyz, intensity, scan_id=np.arange(6, dtype=np.int32))
    down = voxel_downsample(cloud, 1.0)
    got_xyz, got_i, got_scan = _sort_rows(down.xyz, down.intensity, down.scan_id)
    np.testing.assert_allclose(got_xyz, [[-0.3, -0.5, 0.3], [0.2, 0.3, 0.5], [1.5, 0.5, 0.5]])
    np.testing.assert_allclose(got_i, [3.0, 2.0, 5.0])
    np.testing.assert_array_equal(got_scan, [3, 0, 2])  # the voxel's first point's scan_id
    assert down.intensity.dtype == np.float32


def test_voxel_downsample_of_a_dense_grid_keeps_one_point_per_voxel():
    rng = np.random.default_rng(1)
    centres = np.stack(np.meshgrid(*[np.arange(10)] * 3), axis=-1).reshape(-1, 3) * 0.05 + 0.025
    xyz = np.repeat(centres, 7, axis=0) + rng.uniform(-0.02, 0.02, size=(len(centres) * 7, 3))
    down = voxel_downsample(PointCloud(xyz, np.ones(len(xyz), np.float32)), 0.05)
    assert len(down) == len(centres)

    def voxel_of(points):
        return np.floor(points / 0.05).astype(int)

    got_xyz, want_xyz = _sort_rows(voxel_of(down.xyz), down.xyz)[1], _sort_rows(voxel_of(centres), centres)[1]
    np.testing.assert_allclose(got_xyz, want_xyz, atol=0.02)  # each centroid near its voxel's centre


def _synthetic_scan(n_rings: int = 16, per_ring: int = 400, seam: float = 0.3, seed: int = 0) -> np.ndarray:
    """Points ring by ring (top first), each ring one azimuth sweep from the seam, with small jitter."""
    rng = np.random.default_rng(seed)
    elevation = np.repeat(np.radians(np.linspace(2, -24, n_rings)), per_ring)
    sweep = np.tile(np.linspace(0, 2 * np.pi, per_ring, endpoint=False), n_rings)
    azimuth = seam + sweep + rng.normal(0, 0.002, size=sweep.size)
    distance = rng.uniform(5, 40, size=sweep.size)
    return np.column_stack(
        [
            distance * np.cos(elevation) * np.cos(azimuth),
            distance * np.cos(elevation) * np.sin(azimuth),
            distance * np.sin(elevation),
        ]
    )


def test_estimate_rings_recovers_the_sweeps():
    scan = _synthetic_scan()
    ring = estimate_rings(scan, n_rings=16)
    np.testing.assert_array_equal(ring, np.repeat(np.arange(16), 400))
    assert ring.dtype == np.int16


def test_estimate_rings_falls_back_to_elevation_for_an_unordered_cloud():
    scan = _synthetic_scan()
    shuffled = np.random.default_rng(2).permutation(len(scan))
    ring = estimate_rings(scan[shuffled], n_rings=16)
    np.testing.assert_array_equal(ring, np.repeat(np.arange(16), 400)[shuffled])


def test_ring_normalization_removes_injected_gains():
    rng = np.random.default_rng(3)
    n_rings, per_ring = 32, 3000
    ring = np.repeat(np.arange(n_rings), per_ring).astype(np.int16)
    reflectivity = rng.beta(2, 5, size=ring.size)  # the same surfaces seen by every laser
    gains = rng.uniform(0.6, 1.4, size=n_rings)
    raw = (reflectivity * gains[ring]).astype(np.float32)
    raw[rng.random(ring.size) < 0.1] = 0.0  # KITTI-like exact zeros
    medians_before = np.array([np.median(raw[ring == r]) for r in range(n_rings)])
    normalized = normalize_ring_intensity(raw, ring)
    medians_after = np.array([np.median(normalized[ring == r]) for r in range(n_rings)])
    global_median = np.median(raw)
    assert np.ptp(medians_before) > 0.3 * global_median  # the gains were visible
    np.testing.assert_allclose(medians_after, global_median, rtol=0.03)
    for r in (0, 7):  # order within a ring is preserved, and ties (the zeros) share one value
        members = ring == r
        order = np.argsort(raw[members], kind="stable")
        assert np.all(np.diff(normalized[members][order]) >= 0)
        assert np.unique(normalized[members][raw[members] == 0]).size == 1


def test_ring_normalization_leaves_unknown_rings_alone():
    intensity = np.linspace(0, 1, 200, dtype=np.float32)
    ring = np.where(np.arange(200) < 100, 0, -1).astype(np.int16)
    out = normalize_ring_intensity(intensity, ring)
    np.testing.assert_array_equal(out[100:], intensity[100:])
    with pytest.raises(PointCloudError, match="differ in shape"):
        normalize_ring_intensity(intensity, ring[:10])


def _wall_and_mover(n_scans: int = 5) -> PointCloud:
    """A wall (plane x = 10.05) sampled densely by every scan, and a car-sized box seen only by scan 2."""
    rng = np.random.default_rng(4)
    parts, scan_ids = [], []
    for scan in range(n_scans):
        # Kept 5 cm inside the 30 cm cell borders so that the noise does not spill into edge cells.
        wall = np.column_stack(
            [np.full(4000, 10.05), rng.uniform(-2.95, 2.95, 4000), rng.uniform(0.05, 2.95, 4000)]
        ) + rng.normal(0, 0.005, size=(4000, 3))
        parts.append(wall)
        scan_ids.append(np.full(4000, scan))
    mover = rng.uniform([4, -1, 0], [6, 1, 1.5], size=(2000, 3))
    parts.append(mover)
    scan_ids.append(np.full(2000, 2))
    xyz = np.concatenate(parts)
    return PointCloud(xyz, np.ones(len(xyz), np.float32), scan_id=np.concatenate(scan_ids).astype(np.int32))


def test_static_filter_drops_a_mover_and_keeps_the_wall():
    cloud = _wall_and_mover()
    kept = static_filter(cloud, cell_m=0.3, min_scans=3)
    is_wall = np.abs(cloud.xyz[:, 0] - 10.05) < 0.1
    kept_wall = np.abs(kept.xyz[:, 0] - 10.05) < 0.1
    assert kept_wall.all()  # nothing but wall survives
    assert kept_wall.sum() == is_wall.sum()  # and all of the wall does
    assert static_filter(cloud, 0.3, 0) is cloud


def test_static_filter_needs_scan_ids():
    cloud = PointCloud(np.zeros((3, 3)), np.zeros(3, np.float32), source="upload.pcd")
    with pytest.raises(PointCloudError, match=r"upload\.pcd: static-map filtering needs the scan id"):
        static_filter(cloud, 0.3, 3)


def test_build_map_from_scans_places_scans_at_their_poses():
    scan = _synthetic_scan(n_rings=8, per_ring=300)
    cloud = PointCloud(scan, np.linspace(0, 1, len(scan), dtype=np.float32))
    poses = np.stack([make_pose(np.eye(3), [0, 0, 0]), make_pose(np.eye(3), [100, 0, 0])])
    config = MapBuildConfig(voxel_size_m=0.0, static_min_scans=0, ring_normalization=False, n_rings=8)
    built = build_map_from_scans([cloud, cloud], poses, config)
    np.testing.assert_allclose(built.xyz, np.concatenate([scan, scan + [100, 0, 0]]))
    np.testing.assert_array_equal(built.scan_id, np.repeat([0, 1], len(scan)))
    np.testing.assert_array_equal(built.ring, np.tile(np.repeat(np.arange(8), 300), 2))
    with pytest.raises(PointCloudError, match=r"2 scans need \(2, 4, 4\) poses"):
        build_map_from_scans([cloud, cloud], poses[:1], config)
