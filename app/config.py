"""Every tunable of the method in one place, one dataclass per stage (hloc-style config per stage).

Stages read only their own section. The CLI and the service build these from defaults plus user overrides
(``dataclasses.replace``); the service's runtime settings (paths, keys, limits) live in ``app.settings``.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class MapBuildConfig:
    """Turning scans (or an uploaded cloud) into a map cloud. See app/io/mapbuild.py."""

    voxel_size_m: float = 0.05
    # Static-map filtering: drop points in cells observed by fewer than `static_min_scans` scans
    # (moving cars otherwise leave trails through the map). 0 disables it.
    static_cell_m: float = 0.30
    static_min_scans: int = 3
    # Per-laser (ring) intensity normalization for spinning LiDARs.
    ring_normalization: bool = True
    n_rings: int = 64


@dataclass(frozen=True)
class ProjectionConfig:
    """Offline map projection into HEC panoramas and the per-query perspective renderer."""

    interval_m: float = 1.0
    radius_m: float = 50.0
    face_px: int = 480
    hec: bool = True  # False: plain perspective cube faces (ablation)
    equalization: bool = True  # histogram equalization over the whole map's intensities
    clahe: bool = True
    clahe_clip: float = 2.5
    clahe_tiles: int = 8
    # Splat footprint radius in px = clip(splat_scale / depth_m, 0, splat_max_px) at 480 px faces.
    splat_scale: float = 20.0
    splat_max_px: int = 4
    # Soft z-buffer: pixel value = mean intensity of the points within this depth band of the nearest one.
    soft_zbuffer: bool = True
    depth_band_m: float = 0.2
    depth_band_rel: float = 0.03
    # Hole filling: fill an empty pixel only when at least this many of its 8 neighbours are filled.
    fill_min_neighbours: int = 3


@dataclass(frozen=True)
class LocalizationConfig:
    """Fine relocalization: two-stage matching, lifting to 3D, covisibility filter, PnP. See app/localization."""

    max_keypoints: int = 2048
    # Which map image the query is matched against: "panorama" (the retrieved HEC window) or "render"
    # (a perspective render of the map at the current estimate with the query intrinsics).
    map_view: str = "panorama"
    render_rounds: int = 1  # "render" only: render, match, PnP, re-render at the new estimate, ...
    # Two-stage matching: DBSCAN over the stage-1 matches' joint (query x, y, map x, y) positions in
    # working-resolution pixels; a pair whose largest cluster is smaller than min_cluster_matches is dropped.
    two_stage: bool = True
    cluster_eps_px: float = 48.0
    cluster_min_samples: int = 4
    min_cluster_matches: int = 8
    crop_margin_frac: float = 0.15  # of the box size, on each side
    crop_margin_px: int = 16
    crop_max_side_px: int = 1024  # both crops are zoomed by one common factor, capped by this
    dedup_px: float = 2.0  # stage-2 matches this close (query and map side) to a kept match are duplicates
    lift_radius_px: int = 2  # a keypoint on an empty pixel takes the nearest valid pixel within this radius
    covisibility_filter: bool = True
    min_covisibility: int = 3  # capped at the number of panoramas in the map
    # PnP: "poselib" (LO-RANSAC + LM) or "opencv" (USAC MAGSAC++ + solvePnPRefineLM).
    solver: str = "poselib"
    ransac_threshold_deg: float = 0.5  # inlier threshold as an angle: fx * tan(threshold) pixels
    ransac_confidence: float = 0.9999
    ransac_max_iterations: int = 10000
    refine_iterations: int = 100
    min_inliers: int = 20
    min_inlier_ratio: float = 0.1
    covariance: bool = True
