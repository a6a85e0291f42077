"""The splat z-buffer shared by the HEC panoramas and the perspective renders (docs/decisions.md).

Hole-filled pixels carry intensity only (index -1, depth 0): no map point was seen there."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from app.config import ProjectionConfig
from app.errors import CameraError
from app.io.types import PinholeCamera
from app.projection.intensity import apply_clahe


@dataclass(frozen=True)
class Raster:
    intensity: np.ndarray  # float32 (H, W) in [0, 1], NaN where empty
    depth: np.ndarray  # float32 (H, W) range or camera z, 0 where empty (hole-filled pixels included)
    index: np.ndarray  # int32 (H, W) index into the rasterized points, -1 where empty or hole-filled


@dataclass(frozen=True)
class Render:
    """A perspective render of the map; ``intensity`` is before CLAHE, for dense scores such as NMI."""

    image: np.ndarray  # uint8 (H, W)
    depth: np.ndarray  # float32 (H, W) camera z, 0 empty
    point_index: np.ndarray  # int32 (H, W) index into the map cloud, -1 empty
    intensity: np.ndarray  # float32 (H, W), NaN empty

    @property
    def image_u8(self) -> np.ndarray:
        return self.image

    @property
    def valid(self) -> np.ndarray:
        return self.point_index >= 0


def splat_radius_px(depth: np.ndarray, focal_px: float, config: ProjectionConfig) -> np.ndarray:
    """Integer splat radius per point: clip(floor(splat_radius_m * focal_px / depth), 0, splat_max_px)."""
    with np.errstate(divide="ignore", invalid="ignore"):  # NaN depths (invalid points) give garbage radii
        radius = np.floor(np.float32(config.splat_radius_m * focal_px) / depth)
        return np.clip(radius, 0, config.splat_max_px).astype(np.int8)


@lru_cache(maxsize=16)
def _disc_ring(radius: int) -> tuple[np.ndarray, np.ndarray]:
    """Offsets (dx, dy) in the disc dx^2 + dy^2 <= r^2 of ``radius`` but not in that of ``radius - 1``."""

    def disc(r: int) -> set[tuple[int, int]]:
        dy, dx = np.mgrid[-r : r + 1, -r : r + 1]
        inside = dx * dx + dy * dy <= r * r
        return set(zip(dx[inside].tolist(), dy[inside].tolist(), strict=True))

    ring = sorted(disc(radius) - (disc(radius - 1) if radius > 0 else set()))
    offsets = np.array(ring, dtype=np.int32).reshape(-1, 2)
    return offsets[:, 0].copy(), offsets[:, 1].copy()


_ID_BITS = np.uint64(32)
_ID_MASK = np.uint64(0xFFFFFFFF)


class Canvas:
    """Padded by 2x the largest splat radius (no bounds checks) and >= 1 px, where invalid points park."""

    def __init__(self, width: int, height: int, max_radius: int) -> None:
        self.width, self.height, self.max_radius = width, height, max_radius
        self.pad = max(2 * max_radius, 1)
        self.stride = width + 2 * self.pad
        self.size = self.stride * (height + 2 * self.pad)

    def flat(self, xi: np.ndarray, yi: np.ndarray) -> np.ndarray:
        return (yi + self.pad) * self.stride + (xi + self.pad)

    def offsets(self, ring: int) -> np.ndarray:
        dx, dy = _disc_ring(ring)
        return dy * self.stride + dx

    def crop(self, canvas: np.ndarray) -> np.ndarray:
        grid = canvas.reshape(self.height + 2 * self.pad, self.stride)
        return grid[self.pad : self.pad + self.height, self.pad : self.pad + self.width]


@dataclass(frozen=True)
class Splats:
    base: np.ndarray  # int32 flat canvas pixel of the point's own pixel; 0 (padding) for invalid points
    xi: np.ndarray  # int32 image column (for the wrap-around copies)
    keys: np.ndarray  # uint64, see depth_keys
    depth: np.ndarray  # float32
    weighted: np.ndarray  # complex64 intensity + 1j
    radius: np.ndarray  # int8 splat radius, 0 for invalid points

    @staticmethod
    def empty(n: int) -> Splats:
        return Splats(
            np.empty(n, np.int32),
            np.empty(n, np.int32),
            np.empty(n, np.uint64),
            np.empty(n, np.float32),
            np.empty(n, np.complex64),
            np.empty(n, np.int8),
        )


# Points are prepared in blocks of this many so that the ~40 elementwise steps per point run in the CPU cache.
BLOCK = 65536


def prepare_splats(
    n: int,
    block: Callable[[int, int], tuple[np.ndarray, ...]],
    canvas: Canvas,
) -> Splats:
    """:class:`Splats` of n points; ``block(a, b)`` gives (col, row, depth, intensity, radius, valid) of
    points a..b-1, pixel centres at integers (invalid entries may hold anything, NaN included)."""
    out = Splats.empty(n)
    for a in range(0, n, BLOCK):
        b = min(a + BLOCK, n)
        col, row, depth, intensity, radius, valid = block(a, b)
        _prepare_block(out, a, b, col, row, depth, intensity, radius, valid, canvas)
    return out


def _prepare_block(
    out: Splats, a: int, b: int, col, row, depth, intensity, radius, valid, canvas: Canvas
) -> None:
    with np.errstate(invalid="ignore"):  # NaN coordinates of invalid points: overridden below
        xi = np.rint(col).astype(np.int32)
        yi = np.rint(row).astype(np.int32)
    # Coordinates within half a pixel of the border may round outside it (rint(479.5) = 480): clamp.
    np.clip(xi, 0, canvas.width - 1, out=xi)
    np.clip(yi, 0, canvas.height - 1, out=yi)
    base = canvas.flat(xi, yi)
    base *= valid  # invalid points are parked on canvas pixel 0, in the padding that is cropped away
    out.base[a:b] = base
    out.xi[a:b] = xi
    out.radius[a:b] = np.minimum(radius, canvas.max_radius) * valid
    depth = np.asarray(depth, dtype=np.float32)
    out.depth[a:b] = depth
    out.keys[a:b] = depth_keys(depth, a)
    out.weighted[a:b] = intensity
    out.weighted[a:b] += np.complex64(1j)


@dataclass(frozen=True)
class _Group:
    pix: np.ndarray
    keys: np.ndarray
    depth: np.ndarray
    weighted: np.ndarray

    def repeated(self, values: np.ndarray) -> np.ndarray:
        k = self.pix.shape[1]
        return values if k == 1 else np.repeat(values, k)


def _groups(
    base: np.ndarray,
    radius: np.ndarray,
    keys: np.ndarray,
    depth: np.ndarray,
    weighted: np.ndarray,
    canvas: Canvas,
    with_centre: bool = True,
) -> list[_Group]:
    """One group per splat ring r (0: the points' own pixels) of the points of radius >= r (nested)."""
    groups = [_Group(base[:, None], keys, depth, weighted)] if with_centre else []
    ring = 1
    while base.size:
        sel = np.flatnonzero(radius >= ring)
        base, radius, keys, depth, weighted = base[sel], radius[sel], keys[sel], depth[sel], weighted[sel]
        if base.size:
            groups.append(_Group(base[:, None] + canvas.offsets(ring), keys, depth, weighted))
        ring += 1
    return groups


def depth_keys(depth: np.ndarray, first_id: int = 0) -> np.ndarray:
    """uint64 keys ``bits(depth) << 32 | id``: positive float32 bits order like values (ties: lower id)."""
    keys = np.ascontiguousarray(depth, dtype=np.float32).view(np.uint32).astype(np.uint64)
    keys <<= _ID_BITS
    keys |= np.arange(first_id, first_id + keys.size, dtype=np.uint64)
    return keys


def rasterize(
    x: np.ndarray,
    y: np.ndarray,
    depth: np.ndarray,
    intensity: np.ndarray,
    radius_px: np.ndarray,
    width: int,
    height: int,
    config: ProjectionConfig,
    *,
    wrap_x: bool = False,
    valid: np.ndarray | None = None,
) -> Raster:
    """Depth-tested splats of points at pixels x, y (centres at integers); ``wrap_x``: panoramas' left and
    right edges meet; points not ``valid`` are ignored. Raster indices index the input points."""
    valid = np.ones(np.shape(depth), bool) if valid is None else np.asarray(valid, bool)
    canvas = Canvas(width, height, config.splat_max_px)

    def block(a: int, b: int) -> tuple[np.ndarray, ...]:
        return x[a:b], y[a:b], depth[a:b], intensity[a:b], np.asarray(radius_px[a:b]), valid[a:b]

    return rasterize_splats(prepare_splats(valid.size, block, canvas), canvas, config, wrap_x=wrap_x)


def rasterize_splats(
    splats: Splats, canvas: Canvas, config: ProjectionConfig, *, wrap_x: bool = False
) -> Raster:
    """The z-buffer over prepared :class:`Splats`: nearest key per pixel, then the soft band's mean."""
    width = canvas.width
    radius = splats.radius
    groups = _groups(splats.base, radius, splats.keys, splats.depth, splats.weighted, canvas)
    if wrap_x:
        # Splats that cross the left/right edge are drawn again one panorama width away (their centres fall
        # in the padding, so only the splat rings of the copies are needed).
        xi = splats.xi
        left = np.flatnonzero(xi < radius)
        right = np.flatnonzero(xi + radius >= width)  # int32 + int8 -> int32
        for sel, shift in ((left, width), (right, -width)):
            if sel.size:
                base = splats.base[sel] + np.int32(shift)
                groups += _groups(
                    base,
                    radius[sel],
                    splats.keys[sel],
                    splats.depth[sel],
                    splats.weighted[sel],
                    canvas,
                    False,
                )

    empty = np.iinfo(np.uint64).max
    nearest_canvas = np.full(canvas.size, empty, dtype=np.uint64)
    for group in groups:
        np.minimum.at(nearest_canvas, group.pix.ravel(), group.repeated(group.keys))
    nearest = canvas.crop(nearest_canvas)
    covered = nearest != empty
    index = (nearest & _ID_MASK).astype(np.uint32).view(np.int32)  # empty: 0xFFFFFFFF, i.e. -1
    nearest_depth = (nearest >> _ID_BITS).astype(np.uint32).view(np.float32)  # NaN where empty

    if config.soft_zbuffer:
        zmin = (nearest_canvas >> _ID_BITS).astype(np.uint32).view(np.float32)  # NaN where empty
        limit = zmin + np.maximum(np.float32(config.depth_band_m), np.float32(config.depth_band_rel) * zmin)
        accumulated = np.zeros(canvas.size, dtype=np.complex64)  # real: intensity sum, imaginary: count
        for group in groups:
            in_band = group.depth[:, None] <= limit[group.pix]  # (n, K)
            np.add.at(accumulated, group.pix.ravel(), (group.weighted[:, None] * in_band).ravel())
        accumulated = canvas.crop(accumulated)
        with np.errstate(invalid="ignore", divide="ignore"):
            value = accumulated.real / accumulated.imag  # 0/0 = NaN where empty
    else:
        value = splats.weighted.real[index]  # index -1 where empty: reset just below
        value[~covered] = np.nan
    if config.fill_min_neighbours > 0:
        value = fill_holes(value, config.fill_min_neighbours, wrap_x=wrap_x)
    out_depth = np.nan_to_num(nearest_depth, nan=0.0)
    return Raster(value.astype(np.float32, copy=False), out_depth, index)


def fill_holes(value: np.ndarray, min_neighbours: int, *, wrap_x: bool = False) -> np.ndarray:
    """Fill NaN pixels having >= ``min_neighbours`` finite 8-neighbours with their mean (one pass)."""
    filled = np.isfinite(value)
    known = np.where(filled, value, 0.0).astype(np.float32)
    mask = filled.astype(np.float32)
    if wrap_x:  # the panorama's left and right edges are neighbours
        known = np.concatenate([known[:, -1:], known, known[:, :1]], axis=1)
        mask = np.concatenate([mask[:, -1:], mask, mask[:, :1]], axis=1)
    kernel = (3, 3)
    border = cv2.BORDER_CONSTANT
    n_known = cv2.boxFilter(mask, -1, kernel, normalize=False, borderType=border)
    sum_known = cv2.boxFilter(known, -1, kernel, normalize=False, borderType=border)
    if wrap_x:
        n_known, sum_known = n_known[:, 1:-1], sum_known[:, 1:-1]
    # The centre is empty where we fill, so the 3x3 sums are the neighbours' sums.
    fill = ~filled & (n_known >= min_neighbours - 0.5)
    out = value.copy()
    out[fill] = sum_known[fill] / n_known[fill]
    return out


def to_uint8(intensity: np.ndarray, config: ProjectionConfig) -> np.ndarray:
    """Float intensity in [0, 1] (NaN empty) -> uint8 (0 empty, kept 0 through CLAHE)."""
    empty = ~np.isfinite(intensity)
    image = np.clip(np.nan_to_num(intensity, nan=0.0) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    if config.clahe:
        image = apply_clahe(image, config.clahe_clip, config.clahe_tiles)
        image[empty] = 0
    if config.median_ksize > 1:
        image = cv2.medianBlur(image, int(config.median_ksize))
    return image


def depth_edges(depth: np.ndarray, log_step: float, sigma_px: float = 1.5) -> np.ndarray:
    """Depth-discontinuity strength in [0, 1] per pixel: |Sobel| / 8 of the log depth smoothed over the
    covered pixels (normalized Gaussian, so splat gaps and speckle do not draw edges) over ``log_step``;
    zero where under half the smoothing window is covered (the scan's edge is not the scene's)."""
    covered = (depth > 0).astype(np.float32)
    log_depth = np.log(np.where(depth > 0, depth, 1.0)).astype(np.float32) * covered
    support = cv2.GaussianBlur(covered, (0, 0), sigma_px, borderType=cv2.BORDER_REPLICATE)
    smooth = cv2.GaussianBlur(log_depth, (0, 0), sigma_px, borderType=cv2.BORDER_REPLICATE)
    defined = support > 0.5
    smooth = np.where(defined, smooth / np.maximum(support, 1e-6), 0.0).astype(np.float32)
    gx = cv2.Sobel(smooth, cv2.CV_32F, 1, 0, ksize=3, borderType=cv2.BORDER_REPLICATE)
    gy = cv2.Sobel(smooth, cv2.CV_32F, 0, 1, ksize=3, borderType=cv2.BORDER_REPLICATE)
    strength = np.clip(np.hypot(gx, gy) / np.float32(8.0 * log_step), 0.0, 1.0)
    inner = cv2.erode(defined.astype(np.uint8), np.ones((3, 3), np.uint8), borderType=cv2.BORDER_REPLICATE)
    strength[inner == 0] = 0.0
    return strength


def map_image(raster: Raster, config: ProjectionConfig) -> np.ndarray:
    """The 8-bit map image of a raster: :func:`to_uint8` of its intensity, with the depth-edge channel
    drawn over it where ``config.depth_edge_weight`` > 0 (the brighter of the two per pixel)."""
    image = to_uint8(raster.intensity, config)
    if config.depth_edge_weight > 0:
        edges = depth_edges(raster.depth, config.depth_edge_log_step)
        lifted = np.rint(edges * np.float32(255.0 * config.depth_edge_weight)).astype(np.uint8)
        image = np.maximum(image, lifted)
    return image


def render_points_perspective(
    points_camera: np.ndarray, intensity: np.ndarray, camera: PinholeCamera, config: ProjectionConfig
) -> Raster:
    """Raster of (N, 3) camera-frame points (x right, y down, z forward), z > near_m, range <= radius_m."""
    points = np.ascontiguousarray(np.asarray(points_camera).T, dtype=np.float32)
    return render_perspective_blocks(points.shape[1], lambda a, b: points[:, a:b], intensity, camera, config)


def render_perspective_blocks(
    n: int,
    points_block: Callable[[int, int], np.ndarray],
    intensity: np.ndarray,
    camera: PinholeCamera,
    config: ProjectionConfig,
) -> Raster:
    """:func:`render_points_perspective` with points given block by block as (3, b - a); OpenCV distortion."""
    check_camera(camera)
    canvas = Canvas(camera.width, camera.height, config.splat_max_px)
    focal = 0.5 * (camera.fx + camera.fy)
    near, radius2 = np.float32(config.near_m), np.float32(config.radius_m**2)
    distortion = np.asarray(camera.distortion, np.float64) if any(camera.distortion) else None

    def block(a: int, b: int) -> tuple[np.ndarray, ...]:
        x, y, z = points_block(a, b)
        valid = z > near
        range2 = x * x
        range2 += y * y
        range2 += z * z
        valid &= range2 <= radius2
        if distortion is not None:
            col = np.full(z.shape, np.nan, np.float32)
            row = col.copy()
            front = np.flatnonzero(valid)
            xyz = np.stack([x[front], y[front], z[front]], axis=1).astype(np.float64)
            projected, _ = cv2.projectPoints(xyz, np.zeros(3), np.zeros(3), camera.K, distortion)
            col[front], row[front] = projected[:, 0, 0], projected[:, 0, 1]
        else:
            with np.errstate(divide="ignore", invalid="ignore"):  # z == 0 only for invalid points
                inv_z = np.float32(1.0) / z
                col = x * inv_z
                row = y * inv_z
            col *= np.float32(camera.fx)
            col += np.float32(camera.cx)
            row *= np.float32(camera.fy)
            row += np.float32(camera.cy)
        with np.errstate(invalid="ignore"):
            valid &= col > -0.5
            valid &= col < camera.width - 0.5
            valid &= row > -0.5
            valid &= row < camera.height - 0.5
        return col, row, z, intensity[a:b], splat_radius_px(z, focal, config), valid

    return rasterize_splats(prepare_splats(n, block, canvas), canvas, config)


def check_camera(camera: PinholeCamera) -> None:
    values = (camera.fx, camera.fy, camera.cx, camera.cy)
    if camera.width <= 0 or camera.height <= 0:
        raise CameraError(f"image size must be positive, got {camera.width}x{camera.height}")
    if not all(np.isfinite(v) for v in values) or camera.fx <= 0 or camera.fy <= 0:
        raise CameraError(f"intrinsics must be finite with positive focal lengths, got {values}")
