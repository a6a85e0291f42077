"""research/offset_pairs.py: renders away from the camera and their camera pixels, against the truth."""

from __future__ import annotations

import numpy as np

from app.features.adapt.pairs import random_crop
from app.features.testimage import textured_image
from app.geometry import invert_pose, make_pose, transform_points
from app.io.types import PinholeCamera, PointCloud
from app.projection.panorama import MapProjector
from research.offset_pairs import camera_perturbation, offset_render_pair

CAMERA = PinholeCamera(width=256, height=160, fx=200.0, fy=200.0, cx=127.5, cy=79.5)


def _street_cloud(seed: int = 0) -> PointCloud:
    """A textured wall 7 m ahead and the ground 1.5 m below a camera at the origin looking along +z."""
    rng = np.random.default_rng(seed)
    n = 120000
    wall = np.stack([rng.uniform(-7, 7, n), rng.uniform(-3, 1.5, n), np.full(n, 7.0)], 1)
    ground = np.stack([rng.uniform(-7, 7, n), np.full(n, 1.5), rng.uniform(1, 7, n)], 1)
    xyz = np.concatenate([wall, ground])
    intensity = (0.5 + 0.4 * np.cos(xyz[:, 0] * 2.5) * np.sin(xyz[:, 1] * 3 + xyz[:, 2])).astype(np.float32)
    return PointCloud(xyz, intensity)


def test_a_render_away_from_the_camera_knows_which_camera_pixel_sees_each_of_its_points():
    """camera_xy of a render made from another viewpoint is where its map points project in the true camera
    (ground truth from the cloud), and it reduces to the same pixel when the viewpoint is the camera's."""
    cloud = _street_cloud()
    projector = MapProjector(cloud)
    pose = make_pose(np.eye(3), np.array([0.3, -0.1, 0.2]))
    gray = textured_image(CAMERA.width, CAMERA.height)
    same = offset_render_pair(gray, projector, pose, CAMERA, np.eye(4))
    rows, cols = np.nonzero(same.valid)
    assert same.valid.mean() > 0.8
    assert np.median(np.abs(same.camera_xy[rows, cols] - np.stack([cols, rows], 1))) < 0.6
    perturbation = camera_perturbation(0.8, 5.0, np.random.default_rng(3))
    assert 0.05 < np.linalg.norm(perturbation[:3, 3]) <= 0.8 * 1.01
    moved = offset_render_pair(gray, projector, pose, CAMERA, perturbation)
    rows, cols = np.nonzero(moved.valid)
    assert len(rows) > 0.5 * moved.valid.size
    assert np.median(np.abs(moved.camera_xy[rows, cols] - np.stack([cols, rows], 1))) > 3.0  # it moved
    render = projector.render_perspective(pose @ perturbation, CAMERA)
    truth = transform_points(invert_pose(pose), cloud.xyz[render.point_index[rows, cols]])
    expected = np.stack(
        [
            CAMERA.fx * truth[:, 0] / truth[:, 2] + CAMERA.cx,
            CAMERA.fy * truth[:, 1] / truth[:, 2] + CAMERA.cy,
        ],
        1,
    )
    np.testing.assert_allclose(moved.camera_xy[rows, cols], expected, atol=1e-3)
    # Crops of such a pair carry each render-crop pixel's camera-crop pixel, and the crops show them.
    rng = np.random.default_rng(0)
    for _ in range(5):
        camera, _render, valid, to_camera = random_crop(moved, (96, 160), 0.3, rng, max_shift_frac=0.1)
        assert to_camera.shape == (96, 160, 2)
        inside = valid & (to_camera[..., 0] >= 0) & (to_camera[..., 0] <= 159)
        inside &= (to_camera[..., 1] >= 0) & (to_camera[..., 1] <= 95)
        assert inside.mean() > 0.3  # the camera crop is placed where the render crop's points are
