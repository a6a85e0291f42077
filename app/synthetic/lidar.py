"""Spinning multi-beam LiDAR on the mapping drive (no motion distortion); ring 0 is the lowest beam."""

from __future__ import annotations

import multiprocessing
from dataclasses import dataclass

import numpy as np

from app.config import SyntheticTownConfig
from app.geometry import invert_pose, transform_points
from app.io.types import PointCloud, Trajectory
from app.synthetic.raycast import Scene, cast_from_point
from app.synthetic.textures import shade_surfaces
from app.synthetic.town import Town
from app.synthetic.world import Material

MIN_RANGE_M = 2.0
BEAM_DIVERGENCE_RAD = 0.002  # laser spot grows by 2 mm per metre; textures are averaged over it
RANGE_FALLOFF_M = 60.0  # residual falloff after the sensor's own calibration: 1 / (1 + (r / this)^2)
# Intensity falls as floor + (1 - floor) cos(incidence), not cos: rough surfaces are not Lambertian.
INCIDENCE_FLOOR = 0.4
_VOXEL_BITS = 21
_CHUNK_SCANS = 32


@dataclass(frozen=True)
class LidarScan:
    """One revolution in world coordinates, with the ground truth of what each return hit."""

    points: np.ndarray  # (N, 3) world
    intensity: np.ndarray  # (N,) float32 in [0, 1]
    ring: np.ndarray  # (N,) int16
    prim: np.ndarray  # (N,) primitive id that the beam hit
    range_m: np.ndarray  # (N,) measured range


def beam_elevations(config: SyntheticTownConfig) -> np.ndarray:
    """Elevation (rad) of each laser, ring 0 = lowest."""
    top, bottom = config.lidar_vfov_deg
    return np.radians(np.linspace(min(top, bottom), max(top, bottom), config.lidar_beams))


def ring_gains(config: SyntheticTownConfig) -> np.ndarray:
    rng = np.random.default_rng([config.seed, 3])
    return np.clip(1.0 + config.lidar_ring_gain_spread * rng.standard_normal(config.lidar_beams), 0.3, 2.0)


def material_response(config: SyntheticTownConfig) -> tuple[np.ndarray, np.ndarray]:
    """(gain, exponent) per Material of this town's NIR response (ones without lidar_response_jitter)."""
    n = len(Material)
    if config.lidar_response_jitter <= 0:
        return np.ones(n), np.ones(n)
    rng = np.random.default_rng([config.seed, 5])
    spread = config.lidar_response_jitter
    return np.exp(spread * rng.standard_normal(n)), np.exp(0.5 * spread * rng.standard_normal(n))


def jitter_reflectivity(
    reflectivity: np.ndarray, material: np.ndarray, response: tuple[np.ndarray, np.ndarray]
) -> np.ndarray:
    """``reflectivity`` through its material's gain and exponent, clipped to [0, 1]; unknown material: 0."""
    gain, exponent = response
    index = np.clip(material, 0, len(gain) - 1)
    jittered = gain[index] * np.power(np.clip(reflectivity, 0.0, 1.0), exponent[index])
    return np.clip(jittered, 0.0, 1.0) * (material >= 0)


def mapping_trajectory(town: Town, config: SyntheticTownConfig) -> Trajectory:
    """T_world_lidar (x forward, y left, z up) at every scan along the route, timestamps in seconds."""
    step = config.drive_speed_mps / config.scan_rate_hz
    s = np.arange(0.0, town.route_length_m + 1e-9, step)
    xy, yaw = town.route_at(s)
    c, si = np.cos(yaw), np.sin(yaw)
    poses = np.tile(np.eye(4), (s.size, 1, 1))
    poses[:, 0, 0], poses[:, 0, 1], poses[:, 1, 0], poses[:, 1, 1] = c, -si, si, c
    poses[:, :2, 3] = xy
    poses[:, 2, 3] = config.lidar_height_m
    return Trajectory(poses=poses, timestamps=np.arange(s.size) / config.scan_rate_hz, source="synthetic")


def scan_lidar(
    town: Town,
    T_world_lidar: np.ndarray,
    config: SyntheticTownConfig,
    rng: np.random.Generator,
    scene: Scene | None = None,
    gains: np.ndarray | None = None,
) -> LidarScan:
    """One revolution from pose T_world_lidar against `scene` (default: the mapping day's)."""
    scene = town.map_scene if scene is None else scene
    gains = ring_gains(config) if gains is None else gains
    elev = beam_elevations(config)
    n_az = config.lidar_azimuth_steps
    az = rng.uniform(0, 2 * np.pi / n_az) + np.arange(n_az) * (2 * np.pi / n_az)
    ring = np.repeat(np.arange(config.lidar_beams, dtype=np.int16)[None], n_az, axis=0).ravel()
    el_grid, az_grid = np.meshgrid(elev, az)  # (n_az, beams): a column of lasers per firing
    el_nom, az_nom = el_grid.ravel(), az_grid.ravel()
    jitter = np.radians(config.lidar_angle_noise_deg)
    el_true = el_nom + jitter * rng.standard_normal(el_nom.size)
    az_true = az_nom + jitter * rng.standard_normal(az_nom.size)

    def unit(el, a):
        return np.stack([np.cos(el) * np.cos(a), np.cos(el) * np.sin(a), np.sin(el)], axis=1)

    rot = T_world_lidar[:3, :3]
    origin = T_world_lidar[:3, 3]
    true_dirs = unit(el_true, az_true) @ rot.T
    hits = cast_from_point(scene, origin, true_dirs, t_max=config.lidar_range_m)
    measured = hits.t + config.lidar_range_noise_m * rng.standard_normal(hits.t.size)
    keep = hits.hit & (measured > MIN_RANGE_M) & (measured <= config.lidar_range_m)
    if config.lidar_keep_fraction < 1.0:
        keep &= rng.random(keep.size) < config.lidar_keep_fraction
    idx = np.flatnonzero(keep)
    sub = type(hits)(hits.t[idx], hits.prim[idx], hits.point[idx], hits.normal[idx])
    cos_inc = np.abs(np.sum(sub.normal * true_dirs[idx], axis=1))
    footprint = 0.01 + BEAM_DIVERGENCE_RAD * sub.t / np.maximum(cos_inc, 0.2)
    surface = shade_surfaces(town, sub, footprint)
    r = measured[idx]
    incidence = INCIDENCE_FLOOR + (1.0 - INCIDENCE_FLOOR) * cos_inc
    reflectivity = surface.reflectivity
    if config.lidar_response_jitter > 0:
        reflectivity = jitter_reflectivity(reflectivity, surface.material, material_response(config))
    intensity = reflectivity * incidence / (1.0 + (r / RANGE_FALLOFF_M) ** 2) * gains[ring[idx]]
    sigma = config.lidar_intensity_noise
    intensity = intensity * (1 + sigma * rng.standard_normal(idx.size)) + sigma * 0.1 * rng.standard_normal(
        idx.size
    )
    levels = config.lidar_intensity_levels - 1
    intensity = np.round(np.clip(intensity, 0.0, 1.0) * levels) / levels
    points = origin + unit(el_nom[idx], az_nom[idx]) @ rot.T * r[:, None]
    return LidarScan(points, intensity.astype(np.float32), ring[idx], sub.prim, r)


def _voxel_keys(xyz: np.ndarray, voxel: float) -> np.ndarray:
    ijk = np.floor(xyz / voxel).astype(np.int64) + (1 << (_VOXEL_BITS - 1))
    return (ijk[:, 0] << (2 * _VOXEL_BITS)) | (ijk[:, 1] << _VOXEL_BITS) | ijk[:, 2]


def _reduce_voxels(key, xyz_sum, i_sum, count, ring, scan):
    order = np.lexsort((scan, key))
    key, xyz_sum, i_sum, count, ring, scan = (a[order] for a in (key, xyz_sum, i_sum, count, ring, scan))
    first = np.flatnonzero(np.concatenate([[True], key[1:] != key[:-1]]))
    return (
        key[first],
        np.add.reduceat(xyz_sum, first, axis=0),
        np.add.reduceat(i_sum, first),
        np.add.reduceat(count, first),
        ring[first],
        scan[first],
    )


def _scan_chunk(town: Town, config: SyntheticTownConfig, poses: np.ndarray, first: int) -> tuple:
    gains = ring_gains(config)
    parts = []
    for i, pose in enumerate(poses):
        k = first + i
        scan = scan_lidar(town, pose, config, np.random.default_rng([config.seed, 5, k]), gains=gains)
        parts.append(
            (scan.points, scan.intensity.astype(np.float64), scan.ring, np.full(scan.ring.size, k, np.int32))
        )
    xyz, inten, ring, scan_id = (np.concatenate([p[j] for p in parts]) for j in range(4))
    key = _voxel_keys(xyz, config.map_voxel_m) if config.map_voxel_m > 0 else np.zeros(0, np.int64)
    entries = (key, xyz, inten, np.ones(inten.size), ring, scan_id)
    return _reduce_voxels(*entries) if config.map_voxel_m > 0 else entries


_WORKER_STATE: dict = {}


def _worker_chunk(args: tuple[int, int]) -> tuple:
    start, stop = args
    town, config, poses = _WORKER_STATE["town"], _WORKER_STATE["config"], _WORKER_STATE["poses"]
    return _scan_chunk(town, config, poses[start:stop], start)


def simulate_mapping_drive(
    town: Town, config: SyntheticTownConfig | None = None, workers: int = 1
) -> tuple[PointCloud, Trajectory]:
    """(world map cloud, T_world_lidar) along the route; per-scan seeds: independent of ``workers``."""
    config = town.config if config is None else config
    trajectory = mapping_trajectory(town, config)
    n = len(trajectory)
    ranges = [(a, min(a + _CHUNK_SCANS, n)) for a in range(0, n, _CHUNK_SCANS)]
    if workers > 1 and len(ranges) > 1 and "fork" in multiprocessing.get_all_start_methods():
        _WORKER_STATE.update(town=town, config=config, poses=trajectory.poses)
        try:
            context = multiprocessing.get_context("fork")
            with context.Pool(min(workers, len(ranges))) as pool:
                parts = pool.map(_worker_chunk, ranges)
        finally:
            _WORKER_STATE.clear()
    else:
        parts = [_scan_chunk(town, config, trajectory.poses[a:b], a) for a, b in ranges]
    merged = [np.concatenate([p[i] for p in parts]) for i in range(6)]
    if config.map_voxel_m > 0:
        _, xyz_sum, i_sum, count, ring, scan = _reduce_voxels(*merged)
    else:
        _, xyz_sum, i_sum, count, ring, scan = merged
    cloud = PointCloud(
        xyz=xyz_sum / count[:, None],
        intensity=(i_sum / count).astype(np.float32),
        ring=ring.astype(np.int16),
        scan_id=scan.astype(np.int32),
        source=f"synthetic town seed={config.seed}",
    )
    return cloud, trajectory


def lidar_frame_points(scan: LidarScan, T_world_lidar: np.ndarray) -> np.ndarray:
    return transform_points(invert_pose(T_world_lidar), scan.points)
