"""The spinning LiDAR: returns on surfaces, ring geometry, intensity model, the mapping drive's cloud."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import tiny_config

from app.synthetic import (
    Material,
    generate_town,
    mapping_trajectory,
    scan_lidar,
    simulate_mapping_drive,
    surface_distance,
)
from app.synthetic.lidar import beam_elevations, jitter_reflectivity, lidar_frame_points, material_response
from app.synthetic.raycast import RayHits
from app.synthetic.textures import shade_surfaces


@pytest.fixture(scope="module")
def noiseless():
    config = tiny_config(lidar_angle_noise_deg=0.0, lidar_range_noise_m=0.0)
    town = generate_town(config)
    pose = mapping_trajectory(town, config).poses[20]
    return config, town, pose, scan_lidar(town, pose, config, np.random.default_rng(0))


def test_returns_lie_on_the_surface_they_hit(tiny_town):
    config = tiny_town.config
    pose = mapping_trajectory(tiny_town, config).poses[10]
    scan = scan_lidar(tiny_town, pose, config, np.random.default_rng(3))
    assert len(scan.points) > 0.5 * config.lidar_beams * config.lidar_azimuth_steps
    d = surface_distance(tiny_town.prims, scan.prim, scan.points)
    # Range noise moves a return along its ray; pointing jitter moves it sideways by about range x jitter.
    bound = 5 * config.lidar_range_noise_m + 5 * scan.range_m * np.radians(config.lidar_angle_noise_deg)
    assert np.all(d <= bound + 1e-3)
    assert np.median(d) < 2 * config.lidar_range_noise_m  # and the noise is really there, not zero
    assert np.median(d) > 0.1 * config.lidar_range_noise_m


def test_noiseless_returns_are_exactly_on_surfaces_and_rings_match_beams(noiseless):
    config, town, pose, scan = noiseless
    assert np.max(surface_distance(town.prims, scan.prim, scan.points)) < 2e-3
    local = lidar_frame_points(scan, pose)
    elevation = np.arctan2(local[:, 2], np.linalg.norm(local[:, :2], axis=1))
    np.testing.assert_allclose(elevation, beam_elevations(config)[scan.ring], atol=1e-6)
    assert scan.ring.min() == 0 and scan.ring.max() == config.lidar_beams - 1
    r = np.linalg.norm(local, axis=1)
    assert r.min() >= 2.0 and r.max() <= config.lidar_range_m
    np.testing.assert_allclose(r, scan.range_m, atol=1e-6)


def test_intensity_is_quantized_and_follows_reflectivity_not_albedo(noiseless):
    config, town, pose, scan = noiseless
    levels = config.lidar_intensity_levels - 1
    assert scan.intensity.min() >= 0 and scan.intensity.max() <= 1
    np.testing.assert_allclose(scan.intensity * levels, np.round(scan.intensity * levels), atol=1e-4)
    hits = RayHits(
        np.linalg.norm(scan.points - pose[:3, 3], axis=1), scan.prim, scan.points, np.zeros_like(scan.points)
    )
    surface = shade_surfaces(town, hits, np.full(len(scan.prim), 0.02))
    # Reflectivity is a different response of the albedo: correlated, but not the same ordering.

    def rank(a):
        return np.argsort(np.argsort(a))

    rho = np.corrcoef(rank(surface.albedo), rank(surface.reflectivity))[0, 1]
    assert 0.3 < rho < 0.99
    # Foliage is dark to the eye and bright in the near infrared.
    leaves = surface.material == int(Material.FOLIAGE)
    road = surface.material == int(Material.ROAD)
    if leaves.sum() > 20 and road.sum() > 20:
        assert np.median(surface.albedo[leaves]) < np.median(surface.albedo[road]) + 0.05
        assert np.median(scan.intensity[leaves]) > 2 * np.median(scan.intensity[road])


def test_a_towns_nir_response_per_material_scales_its_returns_and_is_fixed_per_town(noiseless):
    config, town, pose, scan = noiseless
    jittered_config = dataclasses.replace(config, lidar_response_jitter=0.5)
    again = scan_lidar(town, pose, jittered_config, np.random.default_rng(0))
    np.testing.assert_array_equal(again.prim, scan.prim)  # the same returns, other intensities
    gain, exponent = material_response(jittered_config)
    assert len(gain) == len(Material) and np.ptp(gain) > 0.1 and np.ptp(exponent) > 0.05
    np.testing.assert_array_equal(material_response(jittered_config)[0], gain)  # one response per town
    other = material_response(dataclasses.replace(jittered_config, seed=config.seed + 1))[0]
    assert not np.allclose(other, gain)
    assert np.all(material_response(config)[0] == 1.0)  # off by default
    # Each material's returns follow its own gain and exponent: the intensity ratio over materials differs.
    hits = RayHits(
        np.linalg.norm(scan.points - pose[:3, 3], axis=1), scan.prim, scan.points, np.zeros_like(scan.points)
    )
    material = shade_surfaces(town, hits, np.full(len(scan.prim), 0.02)).material
    reflectivity = np.array([0.0, 0.25, 0.5, 1.0])
    moved = 0
    for m in np.unique(material):
        expected = np.clip(gain[m] * reflectivity ** exponent[m], 0, 1)
        got = jitter_reflectivity(reflectivity, np.full(4, m), (gain, exponent))
        np.testing.assert_allclose(got, expected)
        mine = (material == m) & (scan.intensity > 0.05)
        if mine.sum() > 50:  # the scan's returns of this material moved with its response
            moved += abs(np.median(again.intensity[mine]) / np.median(scan.intensity[mine]) - 1) > 0.1
    assert moved >= 2
    np.testing.assert_array_equal(
        scan_lidar(town, pose, config, np.random.default_rng(0)).intensity, scan.intensity
    )
    assert np.all(jitter_reflectivity(np.ones(2), np.array([-1, -1]), (gain, exponent)) == 0)


@pytest.fixture(scope="module")
def drive():
    config = tiny_config(map_length_m=30.0, drive_speed_mps=10.0)
    town = generate_town(config)
    cloud, trajectory = simulate_mapping_drive(town, config)
    return config, town, cloud, trajectory


def test_mapping_drive_runs_at_the_scan_rate_along_the_route(drive):
    config, _town, _cloud, trajectory = drive
    assert len(trajectory) == int(30.0 / (10.0 / 10.0)) + 1
    np.testing.assert_allclose(np.diff(trajectory.timestamps), 1 / config.scan_rate_hz)
    steps = np.linalg.norm(np.diff(trajectory.positions, axis=0), axis=1)
    np.testing.assert_allclose(steps, 1.0, atol=0.05)  # 10 m/s at 10 Hz (corners are slightly shorter)
    np.testing.assert_allclose(trajectory.positions[:, 2], config.lidar_height_m)
    # Rotations are proper and z stays up (flat town).
    np.testing.assert_allclose(np.linalg.det(trajectory.poses[:, :3, :3]), 1.0, atol=1e-9)
    np.testing.assert_allclose(trajectory.poses[:, 2, 2], 1.0)


def test_map_cloud_is_voxel_averaged_with_rings_and_scan_ids(drive):
    config, _town, cloud, trajectory = drive
    n = len(cloud)
    assert n > 10000
    assert cloud.ring is not None and cloud.scan_id is not None
    assert set(np.unique(cloud.scan_id)) <= set(range(len(trajectory)))
    assert cloud.ring.max() < config.lidar_beams
    keys = np.floor(cloud.xyz / config.map_voxel_m).astype(np.int64)
    assert len(np.unique(keys, axis=0)) == n  # one point per voxel
    # Every point lies within range of some scan pose.
    d = np.linalg.norm(cloud.xyz[:, None, :] - trajectory.positions[None, ::5], axis=2).min(axis=1)
    assert d.max() <= config.lidar_range_m + 5.0


def test_mapping_drive_is_deterministic_and_independent_of_workers(drive):
    config, _town, cloud, _trajectory = drive
    again, _ = simulate_mapping_drive(generate_town(config), config, workers=2)
    np.testing.assert_array_equal(again.xyz, cloud.xyz)
    np.testing.assert_array_equal(again.intensity, cloud.intensity)
    other, _ = simulate_mapping_drive(
        generate_town(tiny_config(seed=2, map_length_m=30.0, drive_speed_mps=10.0))
    )
    assert len(other) != len(cloud) or not np.array_equal(other.xyz, cloud.xyz)
