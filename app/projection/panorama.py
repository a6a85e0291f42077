"""HEC panoramas of a map and the per-query perspective renderer, over one prepared map (MapProjector)."""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from app.config import ProjectionConfig
from app.errors import PointCloudError, TrajectoryError
from app.io.npyrows import NpyRows
from app.io.types import PinholeCamera, PointCloud
from app.projection.hec import N_FACES, face_focal_px, panorama_pixels_to_directions, side_face_pixels
from app.projection.intensity import (
    equalize_map_intensity,
    rescale_map_intensity,
    smooth_intensity_in_voxels,
)
from app.projection.memory import keep_large_allocations
from app.projection.render import (
    Canvas,
    Raster,
    Render,
    check_camera,
    map_image,
    prepare_splats,
    rasterize_splats,
    render_perspective_blocks,
    splat_radius_px,
)
from app.projection.spatial import CellIndex, Crop

CELL_M = 2.0  # crop cells: small against the 50 m radius and a frustum, few enough for a fast tree query


@dataclass(frozen=True)
class Panorama:
    """One HEC (or cube) panorama, faces [front, right, back, left] left to right."""

    image: np.ndarray  # uint8 (H, 4H)
    point_index: np.ndarray  # int32 (H, 4H) map-cloud index of the nearest point, -1 empty
    depth: np.ndarray  # float32 (H, 4H) range of that point (m), 0 empty
    pose: np.ndarray  # T_map_pano

    @property
    def face_px(self) -> int:
        return int(self.image.shape[0])

    @property
    def valid(self) -> np.ndarray:
        return self.point_index >= 0


def project_hec(points_local: np.ndarray, intensity: np.ndarray, config: ProjectionConfig) -> Raster:
    """Raster of (N, 3) local points (x forward, y left, z up), near_m < range <= radius_m; depth = range."""
    points = np.ascontiguousarray(np.asarray(points_local).T, dtype=np.float32)
    return project_hec_blocks(points.shape[1], lambda a, b: points[:, a:b], intensity, config)


def project_hec_blocks(
    n: int,
    points_block: Callable[[int, int], np.ndarray],
    intensity: np.ndarray,
    config: ProjectionConfig,
    columns: tuple[int, int] | None = None,
) -> Raster:
    """:func:`project_hec` with the local points given block by block as (3, b - a); ``columns`` (x0, n):
    only the points that can reach columns [x0, x0 + n) (mod the width), rasterized on a canvas of those
    columns and a margin: those pixels are exact, the rest of the raster empty."""
    face_px = config.face_px
    width = N_FACES * face_px
    shift, canvas_width = 0, width
    if columns is not None:  # a point reaches the pixels within its splat radius, and their hole fill
        reach = config.splat_max_px + 2
        shift, canvas_width = int(columns[0]) - reach, int(columns[1]) + 2 * reach
    canvas = Canvas(canvas_width, face_px, config.splat_max_px)
    focal = face_focal_px(face_px, config.hec)
    near2, radius2 = np.float32(config.near_m**2), np.float32(config.radius_m**2)

    def block(a: int, b: int) -> tuple[np.ndarray, ...]:
        x, y, z = points_block(a, b)
        x2, y2, z2 = x * x, y * y, z * z
        forward2 = np.maximum(x2, y2)
        range2 = x2 + y2
        range2 += z2
        # On a side face <=> |v| = |z| / max(|x|, |y|) <= 1: tested on squares.
        valid = z2 <= forward2
        valid &= range2 > near2
        valid &= range2 <= radius2
        with np.errstate(divide="ignore", invalid="ignore"):  # forward == 0 only for invalid points
            col, row = side_face_pixels(x, y, z, face_px, config.hec, np.sqrt(forward2))
            if columns is not None:
                # The whole panorama's pixel column (rounded and clamped as a full render does), moved to the
                # canvas: integers, so the canvas rounds them to the same pixels.
                col = np.mod(np.clip(np.rint(col), 0, width - 1) - np.float32(shift), np.float32(width))
                valid &= col < canvas_width
        depth = np.sqrt(range2)
        return col, row, depth, intensity[a:b], splat_radius_px(depth, focal, config), valid

    splats = prepare_splats(n, block, canvas)
    raster = rasterize_splats(splats, canvas, config, wrap_x=columns is None)
    if columns is None:
        return raster
    # Back into a panorama-sized raster at the columns' own x, which CLAHE's tiles need.
    at = np.mod(np.arange(shift, shift + canvas_width), width)
    value = np.full((face_px, width), np.nan, np.float32)
    depth = np.zeros((face_px, width), np.float32)
    index = np.full((face_px, width), -1, np.int32)
    value[:, at], depth[:, at], index[:, at] = raster.intensity, raster.depth, raster.index
    return Raster(value, depth, index)


class MapProjector:
    """One map prepared for projection: intensities equalized and points bucketed into cells once."""

    def __init__(self, cloud: PointCloud, config: ProjectionConfig | None = None) -> None:
        self.config = config or ProjectionConfig()
        _check_cloud(cloud)
        keep_large_allocations()  # see app.projection.memory: saves the page faults of every panorama
        self.cloud = cloud
        if self.config.equalization:
            self.intensity = equalize_map_intensity(cloud.intensity, source=cloud.source)
        else:
            self.intensity = rescale_map_intensity(cloud.intensity, source=cloud.source)
        self.intensity = smooth_intensity_in_voxels(cloud.xyz, self.intensity, self.config.intensity_voxel_m)
        self.origin = cloud.xyz.mean(axis=0)  # float32 points relative to it: < 1 mm within km
        self._cells = CellIndex(cloud.xyz, CELL_M)
        order = self._cells.order
        assert order is not None  # built from points, not loaded from a stored index
        # Stored in cell order so that a crop gathers a few contiguous runs.
        # (3, N): one matrix product moves a crop into a pose's frame, and each axis is a contiguous row.
        self._xyz = np.ascontiguousarray((cloud.xyz[order] - self.origin).T, dtype=np.float32)
        self._intensity = self.intensity[order]
        self._ids = order.astype(np.int32)  # map-cloud index of each stored point

    def __len__(self) -> int:
        return len(self.cloud)

    def _keeps_intensity(self, config: ProjectionConfig) -> bool:
        """Whether ``config`` normalizes intensities as this projector's prepared ones are."""
        return (config.equalization, config.intensity_voxel_m) == (
            self.config.equalization,
            self.config.intensity_voxel_m,
        )

    def with_config(self, config: ProjectionConfig) -> MapProjector:
        """The same map under another config, reusing the prepared arrays unless equalization changes."""
        if not self._keeps_intensity(config):
            return MapProjector(self.cloud, config)
        other = copy.copy(self)
        other.config = config
        return other

    @cached_property
    def point_tree(self) -> cKDTree:
        return cKDTree(self.cloud.xyz, balanced_tree=False)  # see app/geometry.py KD-TREE NOTE

    def points_xyz(self, index: np.ndarray) -> np.ndarray:
        """(N, 3) map coordinates of map-point indices; NaN rows where the index is -1."""
        index = np.asarray(index)
        out = self.cloud.xyz[np.maximum(index, 0)].copy()
        out[index < 0] = np.nan
        return out

    def crop(self, centre_map: np.ndarray, radius_m: float, frustum_planes: np.ndarray | None = None) -> Crop:
        return self._cells.query(np.asarray(centre_map, np.float64), radius_m, frustum_planes)

    def project_panorama(self, T_map_pano: np.ndarray, window: tuple[int, int] | None = None) -> Panorama:
        """The panorama at a LiDAR pose (x forward, y left, z up; tilt kept) of the points within radius_m.
        ``window`` (x0, width): only columns [x0, x0 + width) (mod the width) are guaranteed, and they are
        the full panorama's to the bit; the rest may be empty. A window's view reads and splats ~1/3 of the
        points."""
        pose = _checked_pose(T_map_pano)
        span = None if window is None else exact_render_span(window, self.config)
        planes = None if span is None else _span_planes(pose, span, self.config)
        crop = self.crop(pose[:3, 3], self.config.radius_m, planes)
        raster = project_hec_blocks(
            crop.size,
            self._local_blocks(crop, pose),
            self._crop_intensity(crop),
            self.config,
            columns=span,
        )
        return Panorama(
            image=map_image(raster, self.config),
            point_index=self._map_index(raster.index, crop),
            depth=raster.depth,
            pose=pose,
        )

    def render_perspective(self, T_map_camera: np.ndarray, camera: PinholeCamera) -> Render:
        """The map seen by a pinhole camera (x right, y down, z forward) at a pose; depth is camera z."""
        pose = _checked_pose(T_map_camera)
        check_camera(camera)
        planes = None if any(camera.distortion) else _frustum_planes(pose, camera, self.config.near_m)
        crop = self.crop(pose[:3, 3], self.config.radius_m, planes)
        raster = render_perspective_blocks(
            crop.size, self._local_blocks(crop, pose), self._crop_intensity(crop), camera, self.config
        )
        return Render(
            image=map_image(raster, self.config),
            depth=raster.depth,
            point_index=self._map_index(raster.index, crop),
            intensity=raster.intensity,
        )

    def _local_blocks(self, crop: Crop, pose: np.ndarray) -> Callable[[int, int], np.ndarray]:
        """Block a..b of the crop's points in the frame of ``pose`` (T_map_frame), (3, b - a) float32."""
        points = self._crop_xyz(crop)
        rotation_t = pose[:3, :3].T.astype(np.float32)
        shift = (pose[:3, :3].T @ (pose[:3, 3] - self.origin)).astype(np.float32)[:, None]

        def block(a: int, b: int) -> np.ndarray:
            local = rotation_t @ points[:, a:b]
            local -= shift
            return local

        return block

    def _map_index(self, raster_index: np.ndarray, crop: Crop) -> np.ndarray:
        out = np.full(raster_index.shape, -1, dtype=np.int32)
        hit = raster_index >= 0
        out[hit] = self._ids_at(crop, raster_index[hit])
        return out

    def _ids_at(self, crop: Crop, positions: np.ndarray) -> np.ndarray:
        """Map-point ids of the crop's points at ``positions`` (indices into the gathered crop)."""
        return crop.gather(self._ids)[positions]

    # The crop's prepared points: (3, n) float32 relative to origin, equalized intensity, map-point ids.
    def _crop_xyz(self, crop: Crop) -> np.ndarray:
        return crop.gather(self._xyz)

    def _crop_intensity(self, crop: Crop) -> np.ndarray:
        return crop.gather(self._intensity)

    def save_prepared(self, directory: Path) -> None:
        """What StoredMapProjector needs beside the map's ``xyz.npy``, for a cloud stored in cell order
        (cell_ordered): the cell index and origin, and the equalized intensities."""
        if not np.array_equal(self._ids, np.arange(len(self._ids))):
            raise ValueError("save_prepared needs a cloud in cell order (cell_ordered)")
        arrays: dict[str, Any] = {"origin": self.origin, **self._cells.arrays()}
        np.savez(directory / PREPARED_CELLS, **arrays)
        np.save(directory / PREPARED_INTENSITY, self.intensity.astype(np.float32))


def cell_ordered(cloud: PointCloud) -> PointCloud:
    """The cloud's points in MapProjector's cell order: a stored map's crop is then a few runs of its rows."""
    order = CellIndex(cloud.xyz, CELL_M).order
    assert order is not None
    return cloud.subset(order)


PREPARED_CELLS, PREPARED_INTENSITY = "cells.npz", "render_intensity.npy"


class StoredMapProjector(MapProjector):
    """MapProjector over a stored map in cell order (MapProjector.save_prepared): each crop's points are
    read from the files when a render asks, so memory follows the renders, not the map."""

    def __init__(self, xyz: NpyRows, directory: Path, config: ProjectionConfig) -> None:  # noqa: PLW0231
        self.config = config
        self._points = xyz
        self._intensity_rows = NpyRows(Path(directory) / PREPARED_INTENSITY)
        with np.load(Path(directory) / PREPARED_CELLS) as cells:
            self.origin = cells["origin"]
            self._cells = CellIndex.from_arrays(
                float(cells["cell_m"]), cells["starts"], cells["stops"], cells["centres"]
            )
        if len(self._intensity_rows) != len(xyz):
            raise ValueError(f"{PREPARED_INTENSITY} has {len(self._intensity_rows)} rows, xyz {len(xyz)}")

    def __len__(self) -> int:
        return len(self._points)

    def with_config(self, config: ProjectionConfig) -> MapProjector:
        if not self._keeps_intensity(config):
            raise ValueError("a stored projector keeps the intensity normalization it was prepared with")
        return super().with_config(config)

    @cached_property
    def point_tree(self) -> cKDTree:
        return cKDTree(np.asarray(self._points), balanced_tree=False)

    def points_xyz(self, index: np.ndarray) -> np.ndarray:
        index = np.asarray(index)
        out = self._points.take(np.maximum(index, 0).ravel()).reshape((*index.shape, 3))
        out[index < 0] = np.nan
        return out

    def _runs(self, rows: NpyRows, crop: Crop) -> np.ndarray:
        parts = [rows.rows(a, b) for a, b in zip(crop.starts.tolist(), crop.stops.tolist(), strict=True)]
        return np.concatenate(parts) if parts else rows.rows(0, 0)

    def _crop_xyz(self, crop: Crop) -> np.ndarray:
        rows = self._runs(self._points, crop)
        out = np.empty((3, len(rows)), np.float32)  # (3, n) relative to the origin, in one pass
        np.subtract(rows.T, self.origin[:, None], out=out, casting="same_kind")
        return out

    def _crop_intensity(self, crop: Crop) -> np.ndarray:
        return self._runs(self._intensity_rows, crop)

    def _ids_at(self, crop: Crop, positions: np.ndarray) -> np.ndarray:
        # In cell order a point's id is its slot; only the shown points' (~1 in 5 of a crop's) are looked up.
        return crop.slots(positions.astype(np.int64)).astype(np.int32)


def exact_render_span(window: tuple[int, int], config: ProjectionConfig) -> tuple[int, int] | None:
    """The columns (x0, n) a render must get right so that a window's columns are the full panorama's:
    the window plus the CLAHE tiles its pixels interpolate between. None: the whole panorama (a span over
    half the width, or CLAHE tiles that do not divide the panorama)."""
    width = N_FACES * config.face_px
    x0, n = int(window[0]) % width, int(window[1])
    first, stop = x0, x0 + n
    if config.clahe:
        rows = max(1, int(config.clahe_tiles))  # as app.projection.intensity.apply_clahe
        tiles = max(1, round(rows * width / config.face_px))
        if width % tiles or config.face_px % rows:
            return None
        tile = width // tiles
        # A pixel x blends the tiles floor(x / tile - 1/2) and the next one (OpenCV's CLAHE).
        first = tile * int(np.floor(x0 / tile - 0.5))
        stop = tile * (int(np.floor((x0 + n - 1) / tile - 0.5)) + 2)
    # The median filter and the depth-edge channel look a few pixels further.
    margin = max(int(config.median_ksize), 0) + (12 if config.depth_edge_weight > 0 else 0)
    first, stop = first - margin, stop + margin
    if stop - first > width // 2 - 4 * (config.splat_max_px + 4):  # the wedge of _span_planes < 180 deg
        return None
    return first % width, stop - first


def _span_planes(pose: np.ndarray, span: tuple[int, int], config: ProjectionConfig) -> np.ndarray:
    """(2, 4) map-frame half-spaces n.p + d >= 0 through the pose's origin that hold every direction of
    panorama columns ``span`` (a wedge about the pose's z; a margin covers the splats), for the cell crop."""
    margin = config.splat_max_px + 4
    edges = np.array([span[0] - 0.5 - margin, span[0] + span[1] - 0.5 + margin], np.float64)
    directions = panorama_pixels_to_directions(
        edges, np.full(2, 0.5 * config.face_px - 0.5), config.face_px, config.hec
    )
    azimuth = np.arctan2(-directions[:, 1], directions[:, 0])  # columns grow with atan2(-y, x)
    normals_local = np.array(
        [
            [-np.sin(azimuth[0]), -np.cos(azimuth[0]), 0.0],  # clockwise of the first edge
            [np.sin(azimuth[1]), np.cos(azimuth[1]), 0.0],  # anticlockwise of the last edge
        ]
    )
    return _planes_in_map(normals_local, pose)


def _planes_in_map(normals_local: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(K, 4) map-frame planes n.p + d >= 0 of unit normals (K, 3) through the origin of ``pose``'s frame."""
    normals = normals_local @ pose[:3, :3].T
    return np.concatenate([normals, -(normals @ pose[:3, 3])[:, None]], axis=1)


def render_perspective(
    projector_or_cloud: MapProjector | PointCloud,
    T_map_camera: np.ndarray,
    camera: PinholeCamera,
    config: ProjectionConfig | None = None,
) -> Render:
    """:meth:`MapProjector.render_perspective`; a PointCloud builds a MapProjector per call."""
    if isinstance(projector_or_cloud, MapProjector):
        projector = projector_or_cloud
        if config is not None and config != projector.config:
            projector = projector.with_config(config)
    else:
        projector = MapProjector(projector_or_cloud, config or ProjectionConfig())
    return projector.render_perspective(T_map_camera, camera)


def _frustum_planes(pose: np.ndarray, camera: PinholeCamera, near_m: float) -> np.ndarray:
    """(5, 4) inside-half-space planes n.p + d >= 0 (unit n, p in the map frame) of a pinhole frustum."""
    left = (camera.cx + 0.5) / camera.fx
    right = (camera.width - 0.5 - camera.cx) / camera.fx
    top = (camera.cy + 0.5) / camera.fy
    bottom = (camera.height - 0.5 - camera.cy) / camera.fy
    normals_cam = np.array(
        [[1, 0, left], [-1, 0, right], [0, 1, top], [0, -1, bottom], [0, 0, 1]], dtype=np.float64
    )
    normals_cam /= np.linalg.norm(normals_cam, axis=1, keepdims=True)
    planes = _planes_in_map(normals_cam, pose)
    planes[4, 3] -= near_m
    return planes


def _checked_pose(pose: np.ndarray) -> np.ndarray:
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        raise TrajectoryError(f"a projection pose must be a finite 4x4 matrix, got shape {pose.shape}")
    rotation = pose[:3, :3]
    if not np.allclose(rotation.T @ rotation, np.eye(3), atol=1e-4) or np.linalg.det(rotation) <= 0:
        raise TrajectoryError("a projection pose's rotation is not orthonormal with determinant +1")
    return pose


def _check_cloud(cloud: PointCloud) -> None:
    if len(cloud) == 0:
        raise PointCloudError("the map cloud is empty", source=cloud.source)
    if cloud.xyz.ndim != 2 or cloud.xyz.shape[1] != 3:
        raise PointCloudError(f"xyz must be (N, 3), got {cloud.xyz.shape}", source=cloud.source)
    if cloud.intensity.shape != (len(cloud),):
        raise PointCloudError(
            f"intensity has shape {cloud.intensity.shape}, expected ({len(cloud)},)", source=cloud.source
        )
    if not np.all(np.isfinite(cloud.xyz)):
        raise PointCloudError("the map cloud has NaN or Inf coordinates", source=cloud.source)
