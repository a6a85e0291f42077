"""Scans (or one uploaded cloud) to a map cloud: rings, per-ring normalization, static filter, voxels."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from app.config import MapBuildConfig
from app.errors import PointCloudError
from app.geometry import transform_points
from app.io.types import PointCloud

# A ring needs this many points before its own distribution is trusted for quantile mapping.
MIN_POINTS_PER_RING = 50
# Sweeps shorter than this are seam jitter, not a laser (an HDL-64E ring has ~1000-2200 points).
MIN_POINTS_PER_SWEEP = 32


def _cell_index(xyz: np.ndarray, cell_m: float) -> tuple[np.ndarray, np.ndarray, int]:
    """Integer cell of every point: (inverse (N,) cell id, first point index per cell, number of cells)."""
    cells = np.floor(xyz / cell_m).astype(np.int64)
    cells -= cells.min(axis=0)
    extent = cells.max(axis=0) + 1
    if float(extent[0]) * float(extent[1]) * float(extent[2]) < 2.0**62:
        keys = (cells[:, 0] * extent[1] + cells[:, 1]) * extent[2] + cells[:, 2]
        _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    else:  # a cloud hundreds of km wide at cm cells: slower row-wise unique, still exact
        _, first, inverse = np.unique(cells, axis=0, return_index=True, return_inverse=True)
    return inverse.reshape(-1), first, int(first.size)


def voxel_downsample(cloud: PointCloud, voxel_m: float) -> PointCloud:
    """One point per ``voxel_m`` voxel: centroid, mean intensity, and its first point's ring/scan_id."""
    if voxel_m <= 0 or len(cloud) == 0:
        return cloud
    inverse, first, n_voxels = _cell_index(cloud.xyz, voxel_m)
    counts = np.bincount(inverse, minlength=n_voxels).astype(np.float64)
    xyz: np.ndarray = np.stack(
        [np.bincount(inverse, weights=cloud.xyz[:, k], minlength=n_voxels) for k in range(3)], axis=1
    )
    xyz /= counts[:, None]
    intensity = np.bincount(inverse, weights=cloud.intensity, minlength=n_voxels) / counts

    def pick(a: np.ndarray | None) -> np.ndarray | None:
        return None if a is None else a[first]

    return PointCloud(xyz, intensity.astype(np.float32), pick(cloud.ring), pick(cloud.scan_id), cloud.source)


def _rings_from_elevation(scan_xyz: np.ndarray, n_rings: int) -> np.ndarray:
    elevation = np.arctan2(scan_xyz[:, 2], np.hypot(scan_xyz[:, 0], scan_xyz[:, 1]))
    low, high = elevation.min(), elevation.max()
    span = max(high - low, 1e-9)
    # Ring 0 = highest elevation, as in the HDL-64E scan order.
    ring = ((high - elevation) / span * n_rings).astype(np.int64)
    return np.clip(ring, 0, n_rings - 1).astype(np.int16)


def _refine_ring_starts(elevation: np.ndarray, starts: np.ndarray, half_window: int = 100) -> np.ndarray:
    """Each ring start moved to the sharpest elevation drop within ``half_window`` points (lasers fire at
    azimuth offsets, so the seam places a boundary only to within ~0.1 rad)."""
    if starts.size == 0:
        return starts
    ring_lengths = np.diff(np.concatenate([[0], starts, [elevation.size]]))
    h = 8
    window = int(min(half_window, ring_lengths.min() // 3))
    if window < 1 or ring_lengths.min() < 2 * h + 2:
        return starts
    cumulative = np.concatenate([[0.0], np.cumsum(elevation)])
    candidates = np.clip(starts[:, None] + np.arange(-window, window + 1), h, elevation.size - h)
    before = cumulative[candidates] - cumulative[candidates - h]
    after = cumulative[candidates + h] - cumulative[candidates]
    return candidates[np.arange(starts.size), np.argmax(before - after, axis=1)]


def estimate_rings(scan_xyz: np.ndarray, n_rings: int = 64, seam_margin_rad: float = 0.1) -> np.ndarray:
    """(N,) int16 laser index of one scan's points in native order: a ring starts where the azimuth from the
    seam jumps back by over half a turn; without sweeps in the order, ``n_rings`` uniform elevation bins."""
    xyz = np.asarray(scan_xyz, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise PointCloudError(f"scan coordinates must be (N, 3), got {xyz.shape}")
    if len(xyz) == 0:
        return np.zeros(0, dtype=np.int16)
    azimuth = np.arctan2(xyz[:, 1], xyz[:, 0])
    from_seam = np.mod(azimuth - (azimuth[0] - seam_margin_rad), 2 * np.pi)
    starts = np.flatnonzero(np.diff(from_seam) < -np.pi) + 1
    if not 1 <= starts.size < 1.25 * n_rings:  # not in sweep order
        return _rings_from_elevation(xyz, n_rings)
    # Jitter across the seam fakes a start a few points after a real one, or just before the scan's end.
    starts = starts[np.diff(np.concatenate([[0], starts])) >= MIN_POINTS_PER_SWEEP]
    if starts.size and len(xyz) - starts[-1] < MIN_POINTS_PER_SWEEP:
        starts = starts[:-1]
    elevation = np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1]))
    ring = np.zeros(len(xyz), dtype=np.int64)
    np.add.at(ring, _refine_ring_starts(elevation, starts), 1)
    return np.minimum(np.cumsum(ring), n_rings - 1).astype(np.int16)


def normalize_ring_intensity(intensity: np.ndarray, ring: np.ndarray) -> np.ndarray:
    """(N,) float32: each ring's intensities quantile-mapped onto all points' (laser gains band renders)."""
    intensity = np.asarray(intensity, dtype=np.float32)
    ring = np.asarray(ring)
    if ring.shape != intensity.shape:
        raise PointCloudError(f"ring {ring.shape} and intensity {intensity.shape} differ in shape")
    known = np.flatnonzero(ring >= 0)
    if known.size == 0:
        return intensity.copy()
    global_sorted = np.sort(intensity[known]).astype(np.float64)
    out = intensity.copy()
    order = known[np.argsort(ring[known], kind="stable")]
    boundaries = np.flatnonzero(np.diff(ring[order])) + 1
    for members in np.split(order, boundaries):
        if members.size < MIN_POINTS_PER_RING:
            continue
        _, inverse, counts = np.unique(intensity[members], return_inverse=True, return_counts=True)
        mid_cdf = (np.cumsum(counts) - 0.5 * counts) / members.size
        # Linear interpolation of the global quantile function at mid_cdf.
        position = mid_cdf * (global_sorted.size - 1)
        below = np.minimum(position.astype(np.int64), global_sorted.size - 1)
        above = np.minimum(below + 1, global_sorted.size - 1)
        fraction = position - below
        mapped = global_sorted[below] + fraction * (global_sorted[above] - global_sorted[below])
        out[members] = mapped[inverse.reshape(-1)].astype(np.float32)
    return out


def static_filter(cloud: PointCloud, cell_m: float, min_scans: int) -> PointCloud:
    """Drop points in ``cell_m`` cells seen by fewer than ``min_scans`` scans: moving objects' trails."""
    if min_scans <= 1 or len(cloud) == 0:
        return cloud
    if cloud.scan_id is None:
        raise PointCloudError(
            "static-map filtering needs the scan id of every point (a cloud built from scans); "
            "disable it (static_min_scans = 0) for a single pre-built cloud",
            source=cloud.source or None,
        )
    inverse, _, n_cells = _cell_index(cloud.xyz, cell_m)
    _, scan = np.unique(cloud.scan_id, return_inverse=True)
    n_scans = int(scan.max()) + 1
    cell_scan_pairs = np.unique(inverse.astype(np.int64) * n_scans + scan.reshape(-1))
    scans_per_cell = np.bincount(cell_scan_pairs // n_scans, minlength=n_cells)
    return cloud.subset(scans_per_cell[inverse] >= min_scans)


def build_map_from_scans(
    scans: Sequence[PointCloud], poses: np.ndarray, config: MapBuildConfig, source: str = "map"
) -> PointCloud:
    """One map cloud of scans (sensor frames) at T_world_sensor (N, 4, 4): rings, scan_id, then ``config``."""
    poses = np.asarray(poses, dtype=np.float64)
    if len(scans) == 0:
        raise PointCloudError("no scans to build a map from", source=source)
    if poses.shape != (len(scans), 4, 4):
        raise PointCloudError(f"{len(scans)} scans need ({len(scans)}, 4, 4) poses, got {poses.shape}")
    xyz = np.concatenate([transform_points(pose, scan.xyz) for scan, pose in zip(scans, poses, strict=True)])
    intensity = np.concatenate([scan.intensity for scan in scans]).astype(np.float32)
    scan_id = np.concatenate([np.full(len(scan), i, dtype=np.int32) for i, scan in enumerate(scans)])
    ring = np.concatenate(
        [scan.ring if scan.ring is not None else estimate_rings(scan.xyz, config.n_rings) for scan in scans]
    ).astype(np.int16)
    if config.ring_normalization:
        intensity = normalize_ring_intensity(intensity, ring)
    cloud = PointCloud(xyz, intensity, ring, scan_id, source)
    cloud = static_filter(cloud, config.static_cell_m, config.static_min_scans)
    return voxel_downsample(cloud, config.voxel_size_m)
