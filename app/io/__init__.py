"""io stage: point clouds, trajectories, KITTI sequences and the map build."""

from app.io.kitti import KittiSequence, parse_frames
from app.io.mapbuild import (
    build_map_from_scans,
    estimate_rings,
    normalize_ring_intensity,
    static_filter,
    voxel_downsample,
)
from app.io.pointcloud import read_point_cloud, validate_point_cloud, write_pcd
from app.io.trajectory import (
    check_trajectory_fits_cloud,
    read_kitti_poses,
    read_trajectory,
    read_tum,
    write_tum,
)
from app.io.types import PinholeCamera, PointCloud, Trajectory

__all__ = [
    "KittiSequence",
    "PinholeCamera",
    "PointCloud",
    "Trajectory",
    "build_map_from_scans",
    "check_trajectory_fits_cloud",
    "estimate_rings",
    "normalize_ring_intensity",
    "parse_frames",
    "read_kitti_poses",
    "read_point_cloud",
    "read_trajectory",
    "read_tum",
    "static_filter",
    "validate_point_cloud",
    "voxel_downsample",
    "write_pcd",
    "write_tum",
]
