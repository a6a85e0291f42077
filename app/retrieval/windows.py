"""Sliding windows sized to a query camera: columns ``[j * stride, + width)`` modulo the panorama width,
and the elevation band of a level camera's vertical field of view."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse

from app.config import RetrievalConfig
from app.errors import CameraError
from app.io.types import PinholeCamera
from app.projection.hec import N_FACES, panorama_pixels_to_directions


@dataclass(frozen=True)
class WindowGeometry:
    """Where the sliding windows of every panorama of one map lie."""

    face_px: int  # panorama height (width 4 * face_px)
    width_px: int
    stride_px: int
    elevation_deg: tuple[float, float]  # (low, high)

    def __post_init__(self) -> None:
        if not 0 < self.width_px <= self.panorama_width:
            raise CameraError(f"window width {self.width_px} px outside 1..{self.panorama_width}")
        if self.stride_px <= 0:
            raise CameraError(f"window stride must be positive, got {self.stride_px}")
        if not self.elevation_deg[0] < self.elevation_deg[1]:
            raise CameraError(f"empty elevation band {self.elevation_deg}")

    @property
    def panorama_width(self) -> int:
        return N_FACES * self.face_px

    @property
    def n_windows(self) -> int:
        return int(np.ceil(self.panorama_width / self.stride_px))

    @property
    def key(self) -> tuple[int, int, int, float, float]:
        return (self.face_px, self.width_px, self.stride_px, *self.elevation_deg)

    def columns(self, window: int) -> tuple[int, int]:
        """(x0, width) in panorama pixels of window ``window``; the range [x0, x0 + width) wraps around."""
        if not 0 <= window < self.n_windows:
            raise IndexError(f"window {window} outside 0..{self.n_windows - 1}")
        return int(window * self.stride_px), int(self.width_px)

    def centre_columns(self) -> np.ndarray:
        starts = np.arange(self.n_windows) * self.stride_px
        return np.mod(starts + 0.5 * self.width_px - 0.5, self.panorama_width)


def window_columns(geometry: WindowGeometry, window: int) -> tuple[int, int]:
    return geometry.columns(window)


def crop_window(panorama: np.ndarray, x0: int, width: int) -> np.ndarray:
    """Columns [x0, x0 + width) of a panorama-like array (H, W[, C]), wrapping around its right edge."""
    columns = np.mod(np.arange(x0, x0 + width), panorama.shape[1])
    return np.take(panorama, columns, axis=1)


def horizontal_width_px(hfov_rad: float, face_px: int, hec: bool = True) -> int:
    """Panorama columns spanned by a horizontal field of view centred on a face (HEC: anywhere)."""
    panorama_width = N_FACES * face_px
    half = 0.5 * float(hfov_rad)
    if half >= np.pi - 1e-9:
        return panorama_width
    faces_crossed = np.round(half / (0.5 * np.pi))
    u = np.tan(half - faces_crossed * 0.5 * np.pi)
    u_warped = (4.0 / np.pi) * np.arctan(u) if hec else u
    offset = faces_crossed * face_px + 0.5 * face_px * u_warped
    return int(min(panorama_width, max(1, round(2.0 * offset))))


def camera_elevation_band_deg(camera: PinholeCamera) -> tuple[float, float]:
    """(low, high) viewing elevations of a level camera's bottom and top rows at its principal column."""
    top = np.degrees(np.arctan2(camera.cy, camera.fy))
    bottom = -np.degrees(np.arctan2(camera.height - camera.cy, camera.fy))
    return float(bottom), float(top)


def geometry_for_camera(
    camera: PinholeCamera, face_px: int, hec: bool, config: RetrievalConfig
) -> WindowGeometry:
    """Window geometry matching a query camera's fields of view (stride scaled with face_px / 480)."""
    hfov = camera.horizontal_fov_rad
    if not np.isfinite(hfov) or hfov <= 0:
        raise CameraError(f"horizontal field of view {hfov} rad is not positive", source="camera")
    return _geometry(hfov, camera_elevation_band_deg(camera), face_px, hec, config)


def nominal_geometry(face_px: int, hec: bool, config: RetrievalConfig) -> WindowGeometry:
    """The geometry of the configured nominal camera (the index the map database stores)."""
    return _geometry(np.radians(config.window_hfov_deg), config.window_elevation_deg, face_px, hec, config)


def _geometry(
    hfov_rad: float, elevation_deg: tuple[float, float], face_px: int, hec: bool, config: RetrievalConfig
) -> WindowGeometry:
    stride = max(1, round(config.window_stride_px * face_px / 480))
    band = (round(float(elevation_deg[0]), 1), round(float(elevation_deg[1]), 1))
    width = min(horizontal_width_px(hfov_rad, face_px, hec), N_FACES * face_px)
    return WindowGeometry(face_px=face_px, width_px=width, stride_px=stride, elevation_deg=band)


def pixel_elevations_deg(x: np.ndarray, y: np.ndarray, face_px: int, hec: bool) -> np.ndarray:
    """Viewing elevation (degrees above the pose's horizon) of panorama pixel coordinates."""
    if len(x) == 0:
        return np.zeros((0,), np.float64)
    dirs = panorama_pixels_to_directions(x, y, face_px, hec)
    return np.degrees(np.arcsin(np.clip(dirs[:, 2], -1.0, 1.0)))


def window_membership(
    columns: np.ndarray, elevations_deg: np.ndarray, geometry: WindowGeometry
) -> sparse.csr_matrix:
    """Sparse (n_windows, N) 0/1 matrix of the keypoints (panorama x, elevation) inside each window."""
    n = len(columns)
    in_band = (elevations_deg >= geometry.elevation_deg[0]) & (elevations_deg <= geometry.elevation_deg[1])
    pano_w = geometry.panorama_width
    x = np.mod(np.asarray(columns, np.float64) + 0.5, pano_w)  # pixel left edges at integers
    # Candidate windows: those starting at most `width` columns to the left of x (wrap-around included).
    n_candidates = int(np.ceil(geometry.width_px / geometry.stride_px)) + 1
    first = np.floor(x / geometry.stride_px).astype(np.int64)
    offsets = np.arange(n_candidates, dtype=np.int64)
    window = np.mod(first[:, None] - offsets[None, :], geometry.n_windows)  # (N, n_candidates)
    start = window * geometry.stride_px
    inside = (np.mod(x[:, None] - start, pano_w) < geometry.width_px) & in_band[:, None]
    # Two candidate offsets can name the same window when the windows cover the circle few times.
    rows, cols = window[inside], np.broadcast_to(np.arange(n)[:, None], window.shape)[inside]
    matrix = sparse.csr_matrix(
        (np.ones(len(rows), np.float32), (rows, cols)), shape=(geometry.n_windows, n), dtype=np.float32
    )
    matrix.data[:] = 1.0  # duplicates summed above: membership is 0/1
    return matrix
