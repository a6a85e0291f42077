"""Query camera: pose conventions, agreement with the LiDAR through the ground-truth poses, lighting."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import tiny_config

from app.geometry import invert_pose, transform_points
from app.synthetic import (
    camera_from_config,
    generate_town,
    mapping_trajectory,
    query_lighting,
    query_poses,
    render_camera,
    scan_lidar,
    simulate_queries,
)
from app.synthetic.camera import R_VEHICLE_CAMERA, pixel_rays
from app.synthetic.raycast import cast_rays


@pytest.fixture(scope="module")
def same_pose_pair():
    """A LiDAR scan and a camera image taken from the same pose on the mapping day, without noise."""
    config = tiny_config(
        lidar_angle_noise_deg=0.0, lidar_range_noise_m=0.0, lidar_azimuth_steps=512, camera_noise=0.0
    )
    town = generate_town(config)
    T_world_lidar = mapping_trajectory(town, config).poses[30]
    scan = scan_lidar(town, T_world_lidar, config, np.random.default_rng(0))
    T_world_camera = T_world_lidar.copy()
    T_world_camera[:3, :3] = T_world_lidar[:3, :3] @ R_VEHICLE_CAMERA
    camera = camera_from_config(config)
    render = render_camera(
        town, camera, T_world_camera, query_lighting(config), np.random.default_rng(0), scene=town.map_scene
    )
    return config, town, scan, camera, T_world_camera, render


def test_lidar_points_project_onto_pixels_that_see_the_same_primitive(same_pose_pair):
    _config, _town, scan, camera, T_world_camera, render = same_pose_pair
    local = transform_points(invert_pose(T_world_camera), scan.points)
    front = local[:, 2] > 1.0
    uv = local[front, :2] / local[front, 2:3] * [camera.fx, camera.fy] + [camera.cx, camera.cy]
    px = np.round(uv).astype(np.int64)
    inside = (px[:, 0] >= 0) & (px[:, 0] < camera.width) & (px[:, 1] >= 0) & (px[:, 1] < camera.height)
    assert inside.sum() > 500
    lidar_prim = scan.prim[front][inside]
    camera_prim = render.prim[px[inside, 1], px[inside, 0]]
    agree = lidar_prim == camera_prim
    assert agree.mean() > 0.95  # the rest sit on silhouette edges, half a pixel from another primitive
    # Depth along the pixel's ray matches the LiDAR range from the same centre (up to the rounding).
    depth = render.depth[px[inside, 1], px[inside, 0]]
    r = np.linalg.norm(local[front][inside], axis=1)
    assert np.median(np.abs(depth[agree] - r[agree]) / r[agree]) < 0.01


def test_pixel_rays_follow_the_opencv_pinhole(same_pose_pair):
    _config, _town, _scan, camera, T_world_camera, _render = same_pose_pair
    dirs = pixel_rays(camera, T_world_camera).reshape(camera.height, camera.width, 3)
    local = dirs @ T_world_camera[:3, :3]  # back into the camera frame
    for v, u in ((0, 0), (camera.height - 1, camera.width - 1), (17, 93)):
        expected = np.array([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, 1.0])
        np.testing.assert_allclose(local[v, u], expected / np.linalg.norm(expected), atol=1e-12)


def test_query_poses_are_camera_frames_on_the_streets(tiny_town):
    config = tiny_town.config
    poses, s = query_poses(tiny_town, config, 8)
    for pose in poses:
        R = pose[:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        assert R[:, 1] @ [0, 0, -1] > 0.99  # camera y points down
        assert abs(R[2, 2]) < 0.1  # looking along the street, level within the tilt jitter
    np.testing.assert_allclose(poses[:, 2, 3], config.camera_height_m)
    lane, heading = tiny_town.route_at(s)
    offset = np.linalg.norm(poses[:, :2, 3] - lane, axis=1)
    assert np.all(offset <= config.query_lateral_offset_m + 1e-9)
    forward = poses[:, :3, 2]
    change = np.degrees(np.abs(np.angle(np.exp(1j * (np.arctan2(forward[:, 1], forward[:, 0]) - heading)))))
    assert np.all(change <= config.query_heading_change_deg + 3 * config.query_tilt_deg + 1e-6)


def test_sun_shadows_darken_the_ground(tiny_town):
    config = dataclasses.replace(tiny_town.config, camera_noise=0.0, appearance_change=0.5)
    camera = camera_from_config(config)
    lighting = query_lighting(config)
    pose = query_poses(tiny_town, config, 2)[0][1]
    render = render_camera(tiny_town, camera, pose, lighting, np.random.default_rng(0))
    ground = (render.prim == tiny_town.prims.ground_id).ravel()
    dirs = pixel_rays(camera, pose)[ground]
    points = pose[:3, 3] + dirs * render.depth.ravel()[ground][:, None]
    shadow = cast_rays(
        tiny_town.query_scene, points + [0, 0, 0.02], np.tile(lighting.sun_direction, (len(points), 1))
    )
    gray = render.image_bgr.reshape(-1, 3)[ground].mean(axis=1)
    in_shadow = shadow.hit
    assert 0.02 < in_shadow.mean() < 0.98, "pick a pose with both shadowed and sunlit road"
    assert np.median(gray[in_shadow]) < 0.8 * np.median(gray[~in_shadow])


def test_queries_are_deterministic_from_the_seed(tiny_town):
    a = simulate_queries(tiny_town, n=2)
    b = simulate_queries(generate_town(tiny_town.config), n=2)
    for qa, qb in zip(a, b, strict=True):
        np.testing.assert_array_equal(qa.image_bgr, qb.image_bgr)
        np.testing.assert_array_equal(qa.T_world_camera, qb.T_world_camera)
    assert a[0].image_bgr.shape == (tiny_town.config.camera_height, tiny_town.config.camera_width, 3)
    other = simulate_queries(generate_town(tiny_config(seed=5)), n=1)
    assert not np.array_equal(other[0].image_bgr, a[0].image_bgr)
