"""Query camera: pinhole images ray-cast against the town under another day's light, and their true poses.

One ray per pixel centre (K^-1 (u, v, 1)); T_world_camera axes: x right, y down, z forward.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from app.config import SyntheticTownConfig
from app.geometry import make_pose
from app.io.types import PinholeCamera
from app.synthetic.raycast import Scene, cast_from_point, cast_rays
from app.synthetic.textures import fbm, shade_surfaces
from app.synthetic.town import Town

# Vehicle (x forward, y left, z up) -> camera (x right, y down, z forward): columns are the camera axes.
R_VEHICLE_CAMERA = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
_SHADOW_OFFSET_M = 0.02
_LUMA_BGR = np.array([0.0722, 0.7152, 0.2126])


@dataclass(frozen=True)
class Lighting:
    sun_direction: np.ndarray  # (3,) unit vector towards the sun
    sun_rgb: np.ndarray
    ambient_rgb: np.ndarray
    exposure: float  # multiplies the auto-exposure gain
    gamma: float
    noise: float
    blur_px: float
    weathering: float  # amplitude of the albedo change the LiDAR never saw
    cloud_seed: int


@dataclass(frozen=True)
class CameraRender:
    """A rendered image with its per-pixel ground truth (depth along the ray, primitive id, -1 for sky)."""

    image_bgr: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) metres along the ray, inf for sky
    prim: np.ndarray  # (H, W) int64


@dataclass(frozen=True)
class SyntheticQuery:
    image_bgr: np.ndarray
    camera: PinholeCamera
    T_world_camera: np.ndarray
    route_s_m: float  # arc length along the mapping route the query was taken near


def camera_from_config(config: SyntheticTownConfig) -> PinholeCamera:
    return PinholeCamera(
        config.camera_width,
        config.camera_height,
        config.camera_fx,
        config.camera_fy,
        config.camera_cx,
        config.camera_cy,
    )


def query_lighting(config: SyntheticTownConfig) -> Lighting:
    """Sun, colours and camera response of the query day, from the seed and `appearance_change`."""
    a = config.appearance_change
    rng = np.random.default_rng([config.seed, 7])
    azimuth = np.radians(rng.uniform(0, 360) if config.sun_azimuth_deg is None else config.sun_azimuth_deg)
    elevation = np.radians(np.clip(config.sun_elevation_deg - 25.0 * a, 5.0, 89.0))
    sun = np.array(
        [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)]
    )
    warm = a * rng.uniform(0.3, 1.0)
    sun_rgb = np.array([1.0 + 0.15 * warm, 0.97, 0.9 - 0.2 * warm]) * 1.0
    ambient_rgb = np.array([0.75, 0.85, 1.05]) * (0.5 - 0.3 * a)  # weaker fill light: darker shadows
    exposure_error = 2.0 ** (a * rng.uniform(-0.6, 0.6))
    return Lighting(
        sun,
        sun_rgb,
        ambient_rgb,
        config.exposure * exposure_error,
        config.gamma,
        config.camera_noise,
        config.camera_blur_px,
        0.6 * a,
        int(rng.integers(0, 2**31)),
    )


def pixel_rays(camera: PinholeCamera, T_world_camera: np.ndarray) -> np.ndarray:
    """(H*W, 3) unit ray directions in the world, row-major over pixels."""
    x = ((np.arange(camera.width) - camera.cx) / camera.fx)[None, :]
    y = ((np.arange(camera.height) - camera.cy) / camera.fy)[:, None]
    inv_norm = 1.0 / np.sqrt(x * x + y * y + 1.0)
    r = T_world_camera[:3, :3]
    # world direction = R (x, y, 1) / |(x, y, 1)|, one world axis at a time (skinny matmuls are slow)
    return np.stack([((r[i, 0] * x + r[i, 1] * y) + r[i, 2]) * inv_norm for i in range(3)], axis=-1).reshape(
        -1, 3
    )


def _sky(dirs: np.ndarray, lighting: Lighting) -> np.ndarray:
    el = np.clip(dirs[:, 2], 0.0, 1.0)[:, None]
    horizon, zenith = np.array([0.85, 0.9, 0.95]), np.array([0.35, 0.55, 0.95])
    sky = horizon * (1 - el**0.5) + zenith * el**0.5
    glow = np.clip(dirs @ lighting.sun_direction, 0, 1)[:, None] ** 32 * 1.5
    az = np.arctan2(dirs[:, 1], dirs[:, 0])
    cloud = np.clip(fbm(az * 3.0, el[:, 0] * 6.0, 0.7, lighting.cloud_seed, 0.01, 3) * 2.2, 0, 1)[:, None]
    return (sky * (1 - cloud) + 0.95 * cloud + glow) * 0.6


def render_camera(
    town: Town,
    camera: PinholeCamera,
    T_world_camera: np.ndarray,
    lighting: Lighting,
    rng: np.random.Generator,
    scene: Scene | None = None,
) -> CameraRender:
    """Ray-cast an image of the town (default: the query day's scene) from T_world_camera."""
    scene = town.query_scene if scene is None else scene
    origin = T_world_camera[:3, 3]
    dirs = pixel_rays(camera, T_world_camera)
    hits = cast_from_point(scene, origin, dirs, t_max=250.0)
    idx = np.flatnonzero(hits.hit)
    sub = type(hits)(hits.t[idx], hits.prim[idx], hits.point[idx], hits.normal[idx])
    cos_view = np.abs(np.sum(sub.normal * dirs[idx], axis=1))
    footprint = sub.t / camera.fx / np.maximum(cos_view, 0.25)
    surface = shade_surfaces(town, sub, footprint)

    # Sun light: Lambert term times visibility from a shadow ray towards the sun.
    sun_cos = sub.normal @ lighting.sun_direction
    lit = np.flatnonzero(sun_cos > 0)
    visible = np.zeros(idx.size)
    if lit.size:
        starts = sub.point[lit] + sub.normal[lit] * _SHADOW_OFFSET_M
        shadow = cast_rays(scene, starts, np.broadcast_to(lighting.sun_direction, starts.shape), t_max=300.0)
        visible[lit] = ~shadow.hit
    albedo_rgb = surface.albedo[:, None] * surface.tint
    albedo_rgb *= np.clip(1.0 + lighting.weathering * surface.weathering, 0.3, 1.7)[:, None]
    sky_fill = 0.75 + 0.25 * np.clip(sub.normal[:, 2], 0, 1)  # upward faces see more of the sky
    light = (
        lighting.ambient_rgb * sky_fill[:, None]
        + lighting.sun_rgb * (np.maximum(sun_cos, 0) * visible)[:, None]
    )
    radiance = np.empty((dirs.shape[0], 3))
    radiance[idx] = albedo_rgb * light
    sky = np.flatnonzero(~hits.hit)
    if sky.size:
        radiance[sky] = _sky(dirs[sky], lighting)

    rgb = _develop(radiance, idx, lighting, rng)
    image = rgb.reshape(camera.height, camera.width, 3)[..., ::-1]
    if lighting.blur_px > 0:
        image = cv2.GaussianBlur(image, (0, 0), lighting.blur_px)
    image_u8 = np.clip(np.round(image * 255.0), 0, 255).astype(np.uint8)
    shape = (camera.height, camera.width)
    return CameraRender(np.ascontiguousarray(image_u8), hits.t.reshape(shape), hits.prim.reshape(shape))


def _develop(radiance: np.ndarray, surface_idx: np.ndarray, lighting: Lighting, rng) -> np.ndarray:
    luma = radiance @ np.array([0.2126, 0.7152, 0.0722])
    reference = np.median(luma[surface_idx]) if surface_idx.size else np.median(luma)
    x = radiance * (0.18 / max(reference, 1e-6)) * lighting.exposure
    x = np.clip(x, 0.0, 1.0) ** (1.0 / lighting.gamma)
    x = x + lighting.noise * (rng.standard_normal(x.shape) * (0.5 + np.sqrt(x)))
    return np.clip(x, 0.0, 1.0)


def query_poses(town: Town, config: SyntheticTownConfig, n: int) -> tuple[np.ndarray, np.ndarray]:
    """n camera poses T_world_camera (n, 4, 4) spread along the route, and their route arc lengths."""
    rng = np.random.default_rng([config.seed, 11])
    length = town.route_length_m
    margin = min(15.0, length / 4)
    s = margin + (length - 2 * margin) * (np.arange(n) + rng.uniform(0.1, 0.9, n)) / max(n, 1)
    xy, yaw = town.route_at(s)
    left = np.stack([-np.sin(yaw), np.cos(yaw)], axis=1)
    xy = xy + left * rng.uniform(-1, 1, (n, 1)) * config.query_lateral_offset_m
    yaw = yaw + np.radians(rng.uniform(-1, 1, n) * config.query_heading_change_deg)
    yaw = yaw + np.pi * (rng.random(n) < config.query_reverse_fraction)
    pitch = np.radians(config.query_tilt_deg * rng.standard_normal(n))
    roll = np.radians(config.query_tilt_deg * rng.standard_normal(n))
    poses = np.empty((n, 4, 4))
    for k in range(n):
        rz = _rot_z(yaw[k]) @ _rot_y(pitch[k]) @ _rot_x(roll[k])  # vehicle frame in the world
        poses[k] = make_pose(rz @ R_VEHICLE_CAMERA, [xy[k, 0], xy[k, 1], config.camera_height_m])
    return poses, s


def _rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def simulate_queries(
    town: Town, config: SyntheticTownConfig | None = None, n: int | None = None
) -> list[SyntheticQuery]:
    config = town.config if config is None else config
    n = config.query_count if n is None else n
    camera = camera_from_config(config)
    lighting = query_lighting(config)
    poses, s = query_poses(town, config, n)
    queries = []
    for k in range(n):
        rng = np.random.default_rng([config.seed, 13, k])
        render = render_camera(town, camera, poses[k], lighting, rng)
        queries.append(SyntheticQuery(render.image_bgr, camera, poses[k], float(s[k])))
    return queries
