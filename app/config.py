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
