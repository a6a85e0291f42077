"""Map views (a candidate's map image and per-pixel point index) and optional post-PnP refiners."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache, partial
from typing import Protocol

import cv2
import numpy as np

from app.features.base import Features
from app.geometry import invert_pose, make_pose, transform_points
from app.io.types import PinholeCamera
from app.localization.lifting import Projection
from app.projection.hec import N_FACES, directions_to_panorama_pixels, panorama_pixels_to_directions
from app.retrieval.windows import pixel_elevations_deg
from app.types import Candidate


@dataclass(frozen=True)
class ViewImage:
    """A map image: gray u8 (H, W); point_index (H, W) map-point ids (-1 empty); working_scale: to stage-1
    resolution (one pixel per query working pixel's angle); features: at that resolution, if any; project:
    map points (M, 3) -> (pixels (M, 2), range or depth (M,)) for sub-pixel lifting; viewpoint: T_map_view
    of a camera seeing this image (axis through its centre, y down) for the consistency check."""

    image: np.ndarray
    point_index: np.ndarray
    working_scale: float = 1.0
    features: Features | None = None
    project: Projection | None = None
    label: str = ""
    viewpoint: np.ndarray | None = None
    window: tuple[int, int, int, int] | None = None  # (x0, y0, width, height) in its panorama (window views)
    key: tuple | None = None  # what the image is within its map (equal keys: equal images); None: unique


class MapView(Protocol):
    """for_candidate: the map image for a retrieved candidate (None: nothing to match against)."""

    name: str

    def for_candidate(self, candidate: Candidate) -> ViewImage | None: ...


class Refiner(Protocol):
    """Post-PnP refinement: a clearly better T_map_camera, or None to keep the PnP pose."""

    name: str

    def refine(
        self, T_map_camera: np.ndarray, query_gray: np.ndarray, camera: PinholeCamera, view: MapView
    ) -> np.ndarray | None: ...


class PanoramaSource(Protocol):
    panorama_poses: np.ndarray
    face_px: int
    hec: bool

    def panorama_image(self, k: int) -> np.ndarray: ...

    def panorama_point_index(self, k: int) -> np.ndarray: ...

    def panorama_window(self, k: int, x0: int, width: int) -> tuple[np.ndarray, np.ndarray]: ...

    def panorama_features(self, k: int) -> tuple[Features, np.ndarray]: ...


def features_in_window(
    features: Features, x0: int, y0: int, width: int, height: int, panorama_width: int
) -> Features:
    x = np.mod(features.keypoints[:, 0].astype(np.float64) - x0 + 0.5, panorama_width) - 0.5
    y = features.keypoints[:, 1].astype(np.float64) - y0
    inside = (x < width - 0.5) & (y >= -0.5) & (y < height - 0.5)
    keypoints = np.column_stack([x[inside], y[inside]]).astype(np.float32)
    return Features(keypoints, features.scores[inside], features.descriptors[inside])


def window_rows(
    x0: int, width: int, face_px: int, hec: bool, elevation_deg: tuple[float, float]
) -> tuple[int, int]:
    """(y0, height) of the rows of window [x0, x0 + width) with any elevation in the band (HEC rows vary)."""
    # The geometry repeats every face: cache by the window's offset within its face.
    return _window_rows(
        int(x0) % face_px,
        int(width),
        int(face_px),
        bool(hec),
        (float(elevation_deg[0]), float(elevation_deg[1])),
    )


@lru_cache(maxsize=256)
def _window_rows(
    x0: int, width: int, face_px: int, hec: bool, elevation_deg: tuple[float, float]
) -> tuple[int, int]:
    rows, columns = np.mgrid[0:face_px, x0 : x0 + width]
    elevation = pixel_elevations_deg(np.mod(columns, N_FACES * face_px).ravel(), rows.ravel(), face_px, hec)
    inside = (
        ((elevation >= elevation_deg[0]) & (elevation <= elevation_deg[1])).reshape(rows.shape).any(axis=1)
    )
    if not inside.any():
        return 0, face_px
    first, last = np.flatnonzero(inside)[[0, -1]]
    return int(first), int(last - first + 1)


class PanoramaWindowView:
    """A candidate panorama's window (columns [x0, x0 + width) mod width), rows within ``elevation_deg``."""

    name = "panorama"

    def __init__(
        self,
        db: PanoramaSource,
        window_columns: Callable[[int], tuple[int, int]],
        elevation_deg: tuple[float, float] | None = None,
        stored_features: bool = False,
        working_scale: float = 1.0,
    ) -> None:
        self.db = db
        self.window_columns = window_columns
        self.elevation_deg = elevation_deg
        self.stored_features = stored_features and working_scale == 1.0  # stored at face resolution
        self.working_scale = float(working_scale)

    def for_candidate(self, candidate: Candidate) -> ViewImage:
        x0, width = self.window_columns(candidate.window)
        y0, height = 0, self.db.face_px
        if self.elevation_deg is not None:
            y0, height = window_rows(x0, width, self.db.face_px, self.db.hec, self.elevation_deg)
        k = candidate.panorama_id
        rows = slice(y0, y0 + height)
        features = None
        if self.stored_features:  # the map database's per-face features: no extraction per query
            features = features_in_window(
                self.db.panorama_features(k)[0], x0, y0, width, height, N_FACES * self.db.face_px
            )
        image, point_index = self.db.panorama_window(k, x0, width)
        return ViewImage(
            image=np.ascontiguousarray(image[rows]),
            point_index=np.ascontiguousarray(point_index[rows]),
            working_scale=self.working_scale,
            features=features,
            project=partial(
                project_to_window, self.db.panorama_poses[k], x0, y0, self.db.face_px, self.db.hec
            ),
            label=f"panorama {k} window {candidate.window} (columns {x0}+{width}, rows {y0}+{height})",
            viewpoint=window_viewpoint(self.db.panorama_poses[k], x0, width, self.db.face_px, self.db.hec),
            window=(int(x0), int(y0), int(width), int(height)),
            key=("panorama window", int(k), int(x0), int(y0), int(width), int(height)),
        )

    def at_pose(self, T_map_camera: np.ndarray) -> ViewImage | None:  # noqa: ARG002  map views' common interface
        return None


def project_to_window(
    T_map_pano: np.ndarray, x0: int, y0: int, face_px: int, hec: bool, points_xyz: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (M, 2) of map points in the window crop at panorama pixel (x0, y0), and their range (M,)."""
    local = transform_points(invert_pose(T_map_pano), points_xyz)
    x, y, valid = directions_to_panorama_pixels(local, face_px, hec)
    xy = np.column_stack([np.mod(x - x0 + 0.5, N_FACES * face_px) - 0.5, y - y0])
    xy[~valid] = np.nan
    return xy, np.linalg.norm(local, axis=1)


def project_to_camera(
    T_map_camera: np.ndarray, camera: PinholeCamera, points_xyz: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (M, 2) of map points in a (possibly distorted) camera image, and their depth (NaN behind)."""
    in_camera = transform_points(invert_pose(T_map_camera), points_xyz)
    depth = in_camera[:, 2]
    if camera.distortion and any(camera.distortion):
        xy = cv2.projectPoints(
            in_camera, np.zeros(3), np.zeros(3), camera.K, np.asarray(camera.distortion, np.float64)
        )[0].reshape(-1, 2)
    else:
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = in_camera[:, :2] / depth[:, None] * [camera.fx, camera.fy] + [camera.cx, camera.cy]
    xy[~(depth > 0)] = np.nan
    return xy, np.where(depth > 0, depth, np.nan)


class Renderer(Protocol):
    def render_perspective(self, T_map_camera: np.ndarray, camera: PinholeCamera): ...


def level_camera_pose(T_map_pano: np.ndarray, direction_local: np.ndarray) -> np.ndarray:
    """T_map_camera of a level camera at the panorama's origin facing ``direction_local`` (panorama frame)."""
    forward = np.array([direction_local[0], direction_local[1], 0.0])
    forward /= max(np.linalg.norm(forward), 1e-12)
    up = np.array([0.0, 0.0, 1.0])
    right = np.cross(forward, up)
    R_pano_camera = np.column_stack([right, -up, forward])  # camera x right, y down, z forward
    return T_map_pano @ make_pose(R_pano_camera, np.zeros(3))


def window_viewpoint(T_map_pano: np.ndarray, x0: int, width: int, face_px: int, hec: bool) -> np.ndarray:
    centre = np.array([x0 + 0.5 * width - 0.5])
    direction = panorama_pixels_to_directions(centre, np.array([0.5 * face_px - 0.5]), face_px, hec)[0]
    return level_camera_pose(T_map_pano, direction)


def view_consistency(T_map_camera: np.ndarray, viewpoint: np.ndarray) -> tuple[float, float, float]:
    """(distance m, heading diff deg about the viewpoint's up (-y), tilt diff deg) from a viewpoint."""
    up = -viewpoint[:3, 1]
    distance = float(np.linalg.norm(T_map_camera[:3, 3] - viewpoint[:3, 3]))

    def horizontal(axis: np.ndarray) -> np.ndarray:
        flat = axis - (axis @ up) * up
        return flat / max(np.linalg.norm(flat), 1e-12)

    heading = float(
        np.degrees(
            np.arccos(np.clip(horizontal(T_map_camera[:3, 2]) @ horizontal(viewpoint[:3, 2]), -1.0, 1.0))
        )
    )
    tilt = float(np.degrees(np.arccos(np.clip(-T_map_camera[:3, 1] @ up, -1.0, 1.0))))
    return distance, heading, tilt
