"""Training pairs: a camera image and the map rendered at its true pose (same pixel, same map point)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from app.config import CameraInputConfig
from app.errors import ImageError, ModelError
from app.features.camera_input import camera_to_gray
from app.io.types import PinholeCamera, scale_camera

Log = Callable[[str], None]


@dataclass(frozen=True)
class TrainingPair:
    """camera_gray and render_gray (H, W) uint8 of one view; valid (H, W) bool: render pixels on the map.
    ``camera_xy`` (H, W, 2) float32: the camera pixel that sees each render pixel's map point (NaN: none),
    for renders made away from the camera; None: the render is at the camera's pose (the same pixel)."""

    camera_gray: np.ndarray
    render_gray: np.ndarray
    valid: np.ndarray
    frame: int
    scale: float
    camera_xy: np.ndarray | None = None

    @property
    def valid_fraction(self) -> float:
        return float(np.mean(self.valid))


def scaled_camera(camera: PinholeCamera, scale: float) -> PinholeCamera:
    width, height = max(8, round(camera.width * scale)), max(8, round(camera.height * scale))
    return scale_camera(camera, width / camera.width, width, height)


def render_pair(
    camera_gray: np.ndarray,
    projector,
    T_map_camera: np.ndarray,
    camera: PinholeCamera,
    frame: int = -1,
    scale: float = 1.0,
) -> tuple[TrainingPair, object]:
    """(pair, Render): a preprocessed camera image and the map's render at its pose, both at ``scale``."""
    if camera_gray.shape != (camera.height, camera.width):
        raise ImageError(
            f"camera image is {camera_gray.shape[1]}x{camera_gray.shape[0]} but the camera is "
            f"{camera.width}x{camera.height}",
            source=f"frame {frame}",
        )
    small = scaled_camera(camera, scale)
    gray = camera_gray
    if (small.width, small.height) != (camera.width, camera.height):
        gray = cv2.resize(camera_gray, (small.width, small.height), interpolation=cv2.INTER_AREA)
    render = projector.render_perspective(T_map_camera, small)
    pair = TrainingPair(
        np.ascontiguousarray(gray),
        np.ascontiguousarray(render.image),
        render.point_index >= 0,
        frame,
        float(scale),
    )
    return pair, render


@dataclass(frozen=True)
class CameraView:
    """A preprocessed (camera_to_gray) full-resolution camera image, its T_map_camera and intrinsics."""

    gray: np.ndarray
    T_map_camera: np.ndarray
    camera: PinholeCamera
    frame: int = -1


def view_pairs(
    views: Sequence[CameraView], projector, scales: Sequence[float], log: Log | None = None
) -> list[TrainingPair]:
    pairs = [
        render_pair(view.gray, projector, view.T_map_camera, view.camera, view.frame, scale)[0]
        for view in views
        for scale in scales
    ]
    if log is not None and pairs:
        fractions = [p.valid_fraction for p in pairs]
        log(
            f"pairs: {len(pairs)} ({len(views)} views x {len(scales)} scales), render coverage "
            f"{np.median(fractions):.2f} (median)"
        )
    return pairs


def kitti_views(
    sequence, frames: Sequence[int], camera_index: int, camera_input: CameraInputConfig | None = None
) -> list[CameraView]:
    camera = sequence.camera_intrinsics(camera_index)
    views = []
    for frame in frames:
        path = sequence.image_path(frame, camera_index)
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise ImageError("cannot read the camera image", source=str(path))
        gray = camera_to_gray(image, camera_input, source=str(path))
        views.append(CameraView(gray, sequence.T_world_camera(frame, camera_index), camera, frame))
    return views


def kitti_pairs(
    sequence,
    frames: Sequence[int],
    camera_index: int,
    projector,
    scales: Sequence[float],
    camera_input: CameraInputConfig | None = None,
    log: Log | None = None,
) -> list[TrainingPair]:
    """One pair per (mapping frame, scale): its preprocessed camera image and the render at its true pose."""
    return view_pairs(kitti_views(sequence, frames, camera_index, camera_input), projector, scales, log)


def reprojection_error_px(render, projector, T_map_camera: np.ndarray, camera: PinholeCamera) -> np.ndarray:
    """Per render pixel on the map: px from where its map point projects at ``T_map_camera`` (alignment)."""
    rows, cols = np.nonzero(render.point_index >= 0)
    points = projector.points_xyz(render.point_index[rows, cols])
    rotation, translation = T_map_camera[:3, :3], T_map_camera[:3, 3]
    local = (points - translation) @ rotation  # R^T (p - t), row-wise
    u = camera.fx * local[:, 0] / local[:, 2] + camera.cx
    v = camera.fy * local[:, 1] / local[:, 2] + camera.cy
    return np.hypot(u - cols, v - rows)


def random_crop(
    pair: TrainingPair,
    crop_px: tuple[int, int],
    min_valid: float,
    rng: np.random.Generator,
    tries: int = 8,
    max_shift_frac: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(camera, render, valid, offset) crops: the best-covered of ``tries`` render crops, the camera crop
    shifted by up to max_shift_frac (why: docs/decisions.md); camera px = render px + offset (x, y), or,
    for a pair with camera_xy, offset is (h, w, 2): each render-crop pixel's camera-crop px."""
    height, width = pair.valid.shape
    ch = min(crop_px[0], (height // 32) * 32)
    cw = min(crop_px[1], (width // 32) * 32)
    if ch < 32 or cw < 32:
        raise ModelError(
            f"pair of frame {pair.frame} is {width}x{height} px, too small to crop", source="train-features"
        )
    best, best_fraction = (0, 0), -1.0
    for _ in range(tries):
        top, left = int(rng.integers(0, height - ch + 1)), int(rng.integers(0, width - cw + 1))
        fraction = float(pair.valid[top : top + ch, left : left + cw].mean())
        if fraction > best_fraction:
            best, best_fraction = (top, left), fraction
        if fraction >= min_valid:
            break
    top, left = best
    window = (slice(top, top + ch), slice(left, left + cw))
    # Where the render crop's pixels lie in the camera image (the same place, or camera_xy's median shift).
    ox, oy = 0, 0
    if pair.camera_xy is not None and pair.valid[window].any():
        mapped = pair.camera_xy[window][pair.valid[window]]
        grid = np.stack(np.nonzero(pair.valid[window])[::-1], axis=1) + [left, top]
        ox, oy = (int(round(float(v))) for v in np.nanmedian(mapped - grid, axis=0))
    dy = int(rng.integers(-int(max_shift_frac * ch), int(max_shift_frac * ch) + 1))
    dx = int(rng.integers(-int(max_shift_frac * cw), int(max_shift_frac * cw) + 1))
    camera_top = int(np.clip(top + oy + dy, 0, height - ch))
    camera_left = int(np.clip(left + ox + dx, 0, width - cw))
    camera_window = (slice(camera_top, camera_top + ch), slice(camera_left, camera_left + cw))
    if pair.camera_xy is not None:  # camera-crop px of each render-crop px
        offset = pair.camera_xy[window] - np.array([camera_left, camera_top], np.float32)
    else:
        offset = np.array([left - camera_left, top - camera_top])
    return pair.camera_gray[camera_window], pair.render_gray[window], pair.valid[window], offset


def shifted_into(image: np.ndarray, offset: np.ndarray, fill: float = 0.0) -> np.ndarray:
    """``image`` (camera crop) on the render crop: out[y, x] = image[y + oy, x + ox], else ``fill``."""
    out = np.full_like(image, fill)
    height, width = image.shape[-2:]
    ox, oy = int(offset[0]), int(offset[1])
    ys, xs = slice(max(0, -oy), min(height, height - oy)), slice(max(0, -ox), min(width, width - ox))
    ys_in, xs_in = slice(ys.start + oy, ys.stop + oy), slice(xs.start + ox, xs.stop + ox)
    out[..., ys, xs] = image[..., ys_in, xs_in]
    return out


def augment_crops(
    camera: np.ndarray, render: np.ndarray, valid: np.ndarray, strength: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """(camera, render) uint8 crops with photometric changes scaled by ``strength`` (0: unchanged): camera
    gamma, contrast, brightness, blur and sensor noise; render gamma and multiplicative speckle on ``valid``
    pixels. Why: real cameras and HDL-64E returns vary more than one synthetic day and clean reflectance."""
    if strength <= 0:
        return camera, render
    s = float(strength)
    image = camera.astype(np.float32) / 255.0
    image = image ** np.exp(rng.uniform(-0.4 * s, 0.4 * s))
    image = (image - 0.5) * (1.0 + rng.uniform(-0.3 * s, 0.3 * s)) + 0.5 + rng.uniform(-0.08 * s, 0.08 * s)
    sigma = rng.uniform(0.0, 1.5 * s)
    if sigma > 0.2:
        image = cv2.GaussianBlur(image, (0, 0), sigma)
    image = image + rng.normal(0.0, rng.uniform(0.0, 0.025 * s), image.shape).astype(np.float32)
    camera_out = np.clip(np.rint(image * 255.0), 0, 255).astype(np.uint8)

    lidar = render.astype(np.float32) / 255.0
    lidar = lidar ** np.exp(rng.uniform(-0.3 * s, 0.3 * s))
    speckle = 1.0 + rng.normal(0.0, rng.uniform(0.0, 0.25 * s), lidar.shape).astype(np.float32)
    lidar = np.where(valid, lidar * speckle, lidar)
    render_out = np.clip(np.rint(lidar * 255.0), 0, 255).astype(np.uint8)
    render_out[~valid] = render[~valid]
    return camera_out, render_out
