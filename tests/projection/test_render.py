"""The splat z-buffer and the perspective renderer on constructed points with known answers."""

import dataclasses

import numpy as np
import pytest

from app.config import ProjectionConfig
from app.errors import CameraError
from app.io.types import PinholeCamera, PointCloud
from app.projection.panorama import render_perspective
from app.projection.render import (
    Raster,
    depth_edges,
    fill_holes,
    map_image,
    rasterize,
    render_points_perspective,
    splat_radius_px,
    to_uint8,
)

PLAIN = ProjectionConfig(soft_zbuffer=False, fill_min_neighbours=0, clahe=False, equalization=False)
KITTI = PinholeCamera(width=1226, height=370, fx=707.0912, fy=707.0912, cx=601.8873, cy=183.1104)


def raster(points_xy_depth_intensity, radius, width=20, height=10, config=PLAIN, wrap_x=False):
    pts = np.asarray(points_xy_depth_intensity, dtype=np.float32)
    return rasterize(
        pts[:, 0], pts[:, 1], pts[:, 2], pts[:, 3], np.asarray(radius), width, height, config, wrap_x=wrap_x
    )


def test_nearest_point_wins_whatever_the_drawing_order():
    pts = [[5, 5, 10.0, 0.9], [5, 5, 3.0, 0.1], [5, 5, 7.0, 0.5]]
    for order in ([0, 1, 2], [2, 1, 0], [1, 0, 2]):
        out = raster([pts[i] for i in order], [0, 0, 0])
        assert out.depth[5, 5] == pytest.approx(3.0)
        assert out.intensity[5, 5] == pytest.approx(0.1)
        assert order[out.index[5, 5]] == 1
    assert out.index[0, 0] == -1 and out.depth[0, 0] == 0 and np.isnan(out.intensity[0, 0])


def test_splat_is_a_depth_tested_disc():
    # A near point (radius 2) in front of a far one: the disc covers the far point's pixel; the far point's
    # own splat (radius 0) does not cover the near one.
    out = raster([[10, 5, 2.0, 1.0], [11, 5, 9.0, 0.0]], [2, 0])
    covered = out.index == 0
    ys, xs = np.nonzero(covered)
    assert covered.sum() == 13  # the digital disc dx^2 + dy^2 <= 4
    assert np.all((xs - 10) ** 2 + (ys - 5) ** 2 <= 4)
    assert out.index[5, 11] == 0  # the far point is hidden under the near splat
    # Reverse depths: the far (now radius 2) point no longer covers the near one's pixel.
    out = raster([[10, 5, 9.0, 1.0], [11, 5, 2.0, 0.0]], [2, 0])
    assert out.index[5, 11] == 1 and out.index[5, 10] == 0


def test_splat_radius_grows_as_depth_shrinks_and_is_capped():
    config = ProjectionConfig(splat_radius_m=0.03, splat_max_px=4)
    # floor(0.03 * 707 / depth): 0.21, 1.0, 1.99, 3.03, 7.07, 42.4 -> capped at 4
    radius = splat_radius_px(np.array([100.0, 21.2, 10.66, 7.0, 3.0, 0.5], np.float32), 707.0, config)
    np.testing.assert_array_equal(radius, [0, 1, 1, 3, 4, 4])


def test_soft_zbuffer_averages_the_front_surface_only():
    config = dataclasses.replace(PLAIN, soft_zbuffer=True, depth_band_m=0.2, depth_band_rel=0.0)
    pts = [[3, 3, 10.0, 0.2], [3, 3, 10.15, 0.6], [3, 3, 12.0, 1.0]]
    out = raster(pts, [0, 0, 0], config=config)
    assert out.intensity[3, 3] == pytest.approx(0.4)  # mean of the two within 0.2 m of the nearest
    assert out.depth[3, 3] == pytest.approx(10.0) and out.index[3, 3] == 0
    # The relative band widens with depth: 3 % of 10 m = 0.3 m takes in a point 0.25 m behind.
    config = dataclasses.replace(config, depth_band_rel=0.03)
    out = raster(pts + [[3, 3, 10.25, 0.7]], [0, 0, 0, 0], config=config)
    assert out.intensity[3, 3] == pytest.approx((0.2 + 0.6 + 0.7) / 3)


def test_hole_filling_closes_single_gaps_and_keeps_edges():
    value = np.full((7, 7), np.nan, np.float32)
    value[1:6, 1:6] = 0.5
    value[3, 3] = np.nan  # a hole inside a surface
    value[1:6, 5] = 1.0
    out = fill_holes(value, 3)
    assert out[3, 3] == pytest.approx(0.5)  # 8 filled neighbours, all 0.5
    assert np.isnan(out[0, 0])  # a corner outside the surface has 1 filled neighbour
    assert out[0, 3] == pytest.approx(0.5)  # the border row above the surface has 3 filled neighbours
    assert np.isnan(out[6, 0])


def test_hole_filled_pixels_carry_no_point():
    config = dataclasses.replace(PLAIN, fill_min_neighbours=3)
    pts = [[x, y, 5.0, 0.5] for x in range(2, 7) for y in range(2, 7) if (x, y) != (4, 4)]
    out = raster(pts, np.zeros(len(pts), int), config=config)
    assert out.intensity[4, 4] == pytest.approx(0.5)
    assert out.index[4, 4] == -1 and out.depth[4, 4] == 0


def test_splats_wrap_around_the_panorama_seam():
    out = raster([[0, 5, 2.0, 1.0]], [2], width=20, wrap_x=True)
    assert out.index[5, 19] == 0 and out.index[5, 18] == 0 and out.index[5, 2] == 0
    out = raster([[0, 5, 2.0, 1.0]], [2], width=20, wrap_x=False)
    assert out.index[5, 19] == -1


def test_to_uint8_keeps_empty_pixels_black():
    value = np.array([[np.nan, 0.0, 0.5, 1.0]], np.float32)
    np.testing.assert_array_equal(to_uint8(value, PLAIN), [[0, 0, 128, 255]])


def test_depth_edges_mark_a_depth_step_and_not_a_slanted_plane_or_its_gaps():
    # Left half a wall at 5 m, right half at 20 m (log step 1.39); a plane slanting in depth below;
    # every 7th pixel empty (splat gaps), and an empty band on top (the scan's edge).
    rows, cols = np.mgrid[0:60, 0:80]
    depth = np.where(cols < 40, 5.0, 20.0).astype(np.float32)
    depth[30:] = (4.0 + 0.05 * cols[30:]).astype(np.float32)  # log-depth slope <= 0.0125 per px
    depth[(rows * 80 + cols) % 7 == 0] = 0.0
    depth[:5] = 0.0
    edges = depth_edges(depth, log_step=0.3)
    assert edges.shape == depth.shape and edges.dtype == np.float32
    assert edges.min() >= 0.0 and edges.max() <= 1.0
    assert np.all(edges[8:25, 39:41] == 1.0)  # the step, saturated
    assert edges[8:25, :34].max() < 0.05 and edges[8:25, 46:].max() < 0.05  # flat walls despite the gaps
    assert edges[36:, 5:75].max() < 0.1  # the slanted plane: a slope, not an edge
    assert np.all(edges[:5] == 0.0)  # nothing drawn where the scan has no points


def test_map_image_draws_depth_edges_only_when_asked():
    rng = np.random.default_rng(0)
    intensity = rng.uniform(0.0, 0.4, (40, 60)).astype(np.float32)
    depth = np.where(np.arange(60) < 30, 5.0, 20.0).astype(np.float32)[None].repeat(40, 0)
    raster_ = Raster(intensity, depth, np.zeros((40, 60), np.int32))
    np.testing.assert_array_equal(map_image(raster_, PLAIN), to_uint8(intensity, PLAIN))
    drawn = map_image(raster_, dataclasses.replace(PLAIN, depth_edge_weight=0.6))
    plain = to_uint8(intensity, PLAIN)
    assert np.all(drawn >= plain)  # the brighter of intensity and edge per pixel
    assert np.all(drawn[5:35, 29:31] == 153)  # 0.6 x 255 on the step (intensity below 0.4 x 255)
    np.testing.assert_array_equal(drawn[:, :25], plain[:, :25])  # away from it, intensity unchanged


def plane_cloud(normal_point, spacing=0.02, half=6.0):
    """Points of the plane z = z0 + gx * x (camera frame, camera at the origin looking along +z)."""
    z0, gx = normal_point
    s = np.arange(-half, half, spacing)
    x, y = np.meshgrid(s, s * 0.4)
    z = z0 + gx * x
    xyz = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    return PointCloud(xyz, np.random.default_rng(1).uniform(0, 1, len(xyz)).astype(np.float32))


@pytest.mark.parametrize("soft", [True, False])
def test_perspective_render_of_a_known_plane_gives_the_analytic_depth(soft):
    z0, gx = 5.0, 0.4  # plane z = 5 + 0.4 x, seen from a camera at the origin (identity pose)
    cloud = plane_cloud((z0, gx))
    config = dataclasses.replace(ProjectionConfig(), soft_zbuffer=soft)
    render = render_perspective(cloud, np.eye(4), KITTI, config)
    assert render.image.shape == (KITTI.height, KITTI.width) and render.image.dtype == np.uint8
    valid = render.point_index >= 0
    assert valid.mean() > 0.5
    rows, cols = np.nonzero(valid)
    # Ray of pixel (c, r): (a, b, 1) with a = (c - cx) / fx; it meets the plane where z = z0 / (1 - gx * a).
    a = (cols - KITTI.cx) / KITTI.fx
    analytic = z0 / (1 - gx * a)
    depth = render.depth[rows, cols]
    # The pixel shows the nearest point whose disc covers it: that point is at most its splat radius (+ the
    # rounding of its centre, <= 0.71 px) away in the image. Along the plane du/dx = fx z0 / z^2, so the
    # point's x differs by <= (r + 0.71) z^2 / (fx z0) from the ray's, and its depth by gx times that.
    radius = splat_radius_px(depth, KITTI.fx, config)
    tolerance = gx * (radius + 0.71) * depth**2 / (KITTI.fx * z0) + 1e-4
    assert np.all(np.abs(depth - analytic) <= tolerance)
    assert np.median(np.abs(depth - analytic)) < 0.01
    # Depth is the stored point's camera z.
    np.testing.assert_allclose(depth, cloud.xyz[render.point_index[rows, cols], 2], rtol=1e-6)


def test_perspective_point_index_reprojects_within_its_footprint():
    cloud = plane_cloud((4.0, -0.3), spacing=0.03)
    config = ProjectionConfig()
    render = render_perspective(cloud, np.eye(4), KITTI, config)
    rows, cols = np.nonzero(render.point_index >= 0)
    xyz = cloud.xyz[render.point_index[rows, cols]]
    u = KITTI.fx * xyz[:, 0] / xyz[:, 2] + KITTI.cx
    v = KITTI.fy * xyz[:, 1] / xyz[:, 2] + KITTI.cy
    radius = splat_radius_px(xyz[:, 2].astype(np.float32), 0.5 * (KITTI.fx + KITTI.fy), config)
    # The disc is centred on the rounded projection: within radius + sqrt(0.5) px of the exact one.
    assert np.all(np.hypot(u - cols, v - rows) <= radius + np.sqrt(0.5) + 1e-4)
    # Where no splat is drawn the stored point lands in its pixel (within half a pixel; float32 slack).
    exact = render_perspective(cloud, np.eye(4), KITTI, dataclasses.replace(config, splat_max_px=0))
    rows, cols = np.nonzero(exact.point_index >= 0)
    xyz = cloud.xyz[exact.point_index[rows, cols]]
    assert np.all(np.abs(KITTI.fx * xyz[:, 0] / xyz[:, 2] + KITTI.cx - cols) <= 0.5 + 1e-4)
    assert np.all(np.abs(KITTI.fy * xyz[:, 1] / xyz[:, 2] + KITTI.cy - rows) <= 0.5 + 1e-4)


def test_perspective_render_respects_the_camera_pose():
    # The same plane seen from a camera moved 1 m back along its axis: every depth grows by 1 m.
    cloud = plane_cloud((5.0, 0.0), spacing=0.02)
    config = dataclasses.replace(ProjectionConfig(), radius_m=100.0)
    pose = np.eye(4)
    pose[2, 3] = -1.0
    render = render_perspective(cloud, pose, KITTI, config)
    valid = render.point_index >= 0
    assert valid.mean() > 0.5
    np.testing.assert_allclose(render.depth[valid], 6.0, atol=1e-5)


def test_bad_camera_is_a_typed_error():
    cloud = plane_cloud((5.0, 0.0), spacing=0.2)
    bad = dataclasses.replace(KITTI, fx=float("nan"))
    with pytest.raises(CameraError):
        render_perspective(cloud, np.eye(4), bad)
    with pytest.raises(CameraError):
        render_perspective(cloud, np.eye(4), dataclasses.replace(KITTI, width=0))


def test_camera_frame_points_render_like_the_map_projector():
    cloud = plane_cloud((4.0, 0.2), spacing=0.03)
    config = ProjectionConfig()
    raster = render_points_perspective(cloud.xyz, cloud.intensity, KITTI, config)
    render = render_perspective(cloud, np.eye(4), KITTI, config)
    np.testing.assert_array_equal(raster.index >= 0, render.point_index >= 0)
    np.testing.assert_allclose(raster.depth, render.depth, atol=1e-4)
