"""Synthetic town with ground truth: geometry, textures, a mapping LiDAR, query images, dataset writers."""

from app.synthetic.camera import (
    CameraRender,
    Lighting,
    SyntheticQuery,
    camera_from_config,
    query_lighting,
    query_poses,
    render_camera,
    simulate_queries,
)
from app.synthetic.dataset import SyntheticDatasetPaths, read_synthetic_queries, write_synthetic_dataset
from app.synthetic.lidar import LidarScan, mapping_trajectory, scan_lidar, simulate_mapping_drive
from app.synthetic.raycast import RayHits, Scene, cast_from_point, cast_rays
from app.synthetic.town import SyntheticConfigError, Town, generate_town
from app.synthetic.world import Material, Primitives, surface_distance

__all__ = [
    "CameraRender",
    "LidarScan",
    "Lighting",
    "Material",
    "Primitives",
    "RayHits",
    "Scene",
    "SyntheticConfigError",
    "SyntheticDatasetPaths",
    "SyntheticQuery",
    "Town",
    "camera_from_config",
    "cast_from_point",
    "cast_rays",
    "generate_town",
    "mapping_trajectory",
    "query_lighting",
    "query_poses",
    "read_synthetic_queries",
    "render_camera",
    "scan_lidar",
    "simulate_mapping_drive",
    "simulate_queries",
    "surface_distance",
    "write_synthetic_dataset",
]
