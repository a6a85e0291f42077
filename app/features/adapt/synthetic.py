"""Training views from synthetic towns: what a shipped model may be trained on (KITTI is CC BY-NC-SA)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import numpy as np

from app.config import ProjectionConfig, SyntheticTownConfig
from app.features.adapt.pairs import CameraView
from app.features.camera_input import camera_to_gray
from app.io.mapbuild import normalize_ring_intensity
from app.io.types import PointCloud, Trajectory
from app.projection.panorama import MapProjector
from app.synthetic import generate_town, simulate_mapping_drive, simulate_queries
from app.synthetic.town import Town

Log = Callable[[str], None]


# Generator versions (in a model's training data): 1, the general model's; 2 adds HDL-64E-like noise;
# 3 varies each town's street cross-section, trees and buildings; 4 is 1 with each town's own NIR response
# per material (lidar_response_jitter); 5 is 1 with bollards, bicycle stands, cabinets and traffic lights
# on the sidewalks (street_clutter).
GENERATOR_VERSIONS = (1, 2, 3, 4, 5)
GENERATOR_VERSION = 1


def town_config(
    seed: int, views: int, base: SyntheticTownConfig | None = None, version: int = GENERATOR_VERSION
) -> SyntheticTownConfig:
    """A town per seed: KITTI-like LiDAR and scan spacing, a query day varied from town to town."""
    if version not in GENERATOR_VERSIONS:
        raise ValueError(f"unknown town generator version {version} (known: {GENERATOR_VERSIONS})")
    rng = np.random.default_rng([seed, 2026])
    base = base or SyntheticTownConfig()
    config = replace(
        base,
        seed=seed,
        map_length_m=float(rng.uniform(120, 180)),
        scan_rate_hz=3.0,
        lidar_beams=64,
        lidar_azimuth_steps=2048,
        lidar_ring_gain_spread=float(rng.uniform(0.04, 0.15)),
        lidar_keep_fraction=float(rng.uniform(0.6, 1.0)),
        parked_car_density=float(rng.uniform(0.2, 0.8)),
        query_count=views,
        query_lateral_offset_m=2.0,
        query_heading_change_deg=15.0,
        query_reverse_fraction=0.3,
        appearance_change=float(rng.uniform(0.2, 0.9)),
        exposure=float(rng.uniform(0.7, 1.4)),
        camera_noise=float(rng.uniform(0.005, 0.03)),
        camera_blur_px=float(rng.uniform(0.0, 1.2)),
        sun_elevation_deg=float(rng.uniform(20, 65)),
    )
    if version == 2:  # HDL-64E returns are noisy: renders of a real map show speckle, not clean paint
        config = replace(
            config,
            lidar_keep_fraction=float(rng.uniform(0.5, 1.0)),
            lidar_intensity_noise=float(rng.uniform(0.15, 0.4)),
            lidar_range_noise_m=float(rng.uniform(0.02, 0.05)),
            lidar_angle_noise_deg=float(rng.uniform(0.02, 0.06)),
        )
    if version == 3:  # real streets differ in width, sidewalks, trees and heights; version 1 has one layout
        lowest = float(rng.uniform(4.0, 9.0))
        config = replace(
            config,
            street_width_m=float(rng.uniform(8.5, 15.0)),
            sidewalk_width_m=float(rng.uniform(2.0, 5.0)),
            tree_spacing_m=float(rng.uniform(6.0, 18.0)),
            building_height_m=(lowest, lowest + float(rng.uniform(8.0, 20.0))),
            block_size_m=float(rng.uniform(45.0, 75.0)),
        )
    if version == 4:
        config = replace(config, lidar_response_jitter=float(rng.uniform(0.3, 0.7)))
    if version == 5:
        config = replace(config, street_clutter=float(rng.uniform(0.5, 1.0)))
    return config


def simulated_map(town: Town, config: SyntheticTownConfig, workers: int = 1) -> tuple[PointCloud, Trajectory]:
    """The town's mapping drive as a KITTI map build leaves it: the cloud, its intensities normalized per
    ring as normalize_ring_intensity does for a real drive, and the trajectory."""
    cloud, trajectory = simulate_mapping_drive(town, config, workers=workers)
    if cloud.ring is not None:
        cloud = PointCloud(
            cloud.xyz,
            normalize_ring_intensity(cloud.intensity, cloud.ring),
            cloud.ring,
            cloud.scan_id,
            cloud.source,
        )
    return cloud, trajectory


def synthetic_views(
    config: SyntheticTownConfig, projection: ProjectionConfig | None = None, workers: int = 1
) -> tuple[object, list[CameraView]]:
    """(MapProjector, camera views at true poses) of a town: what a real map gives adapt_to_map."""
    town = generate_town(config)
    cloud, _ = simulated_map(town, config, workers)
    projector = MapProjector(cloud, projection or ProjectionConfig())
    views = [
        CameraView(camera_to_gray(q.image_bgr), q.T_world_camera, q.camera, k)
        for k, q in enumerate(simulate_queries(town, config))
    ]
    return projector, views
