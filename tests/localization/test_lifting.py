"""lift_to_3d on an index image with holes; the covisibility filter."""

from __future__ import annotations

from functools import partial

import numpy as np
import pytest

from app.errors import LidarRelocError
from app.io.types import PinholeCamera, PointCloud
from app.localization.lifting import covisibility_mask, lift_to_3d, subpixel_points
from app.localization.views import project_to_camera
from app.projection.panorama import MapProjector


@pytest.fixture
def index_with_holes() -> np.ndarray:
    """10 x 12 image where pixel (x, y) holds id 100 * y + x, with a 5 x 5 hole centred on (6, 5)."""
    ys, xs = np.mgrid[0:10, 0:12]
    index = (100 * ys + xs).astype(np.int32)
    index[3:8, 4:9] = -1
    return index


def test_keypoints_on_drawn_pixels_take_their_own_point(index_with_holes):
    ids = lift_to_3d(np.array([[0.0, 0.0], [11.2, 9.4], [2.6, 1.4]]), index_with_holes, radius_px=2)
    assert ids.tolist() == [0, 911, 103]  # rounded to the nearest pixel centre


def test_keypoints_in_holes_take_the_nearest_drawn_pixel_or_are_dropped(index_with_holes):
    keypoints = np.array([[4.0, 5.0], [5.0, 5.0], [6.0, 5.0], [7.9, 3.1]])
    ids = lift_to_3d(keypoints, index_with_holes, radius_px=2)
    # (4, 5) -> (3, 5); (5, 5) -> (3, 5) two px left; (6, 5) is 3 px from any drawn pixel; (8, 3) -> (8, 2)
    assert ids.tolist() == [503, 503, -1, 208]
    # Radius 3 reaches four pixels at the same distance; ties go to the upper one (then the left one).
    assert lift_to_3d(keypoints[2:3], index_with_holes, radius_px=3).tolist() == [206]
    assert lift_to_3d(keypoints[:1], index_with_holes, radius_px=0).tolist() == [-1]


def test_keypoints_outside_the_image(index_with_holes):
    ids = lift_to_3d(np.array([[-1.0, 0.0], [-5.0, 0.0], [12.4, 3.0]]), index_with_holes, radius_px=2)
    assert ids.tolist() == [0, -1, 311]


def test_wrap_around_columns():
    index = np.full((4, 8), -1, np.int32)
    index[2, 0] = 7
    assert lift_to_3d(np.array([[7.0, 2.0]]), index, radius_px=1.5, wrap_x=True).tolist() == [7]
    assert lift_to_3d(np.array([[7.0, 2.0]]), index, radius_px=1.5, wrap_x=False).tolist() == [-1]


def test_empty_and_bad_inputs(index_with_holes):
    assert lift_to_3d(np.zeros((0, 2)), index_with_holes).shape == (0,)
    with pytest.raises(LidarRelocError, match="NaN"):
        lift_to_3d(np.array([[np.nan, 1.0]]), index_with_holes)
    with pytest.raises(LidarRelocError, match="point index"):
        lift_to_3d(np.zeros((1, 2)), np.zeros(5, np.int32))


def test_covisibility_mask():
    covisibility = np.array([0, 1, 2, 3, 4, 10], np.int32)
    keep = covisibility_mask(np.array([5, 0, 3, 2, 3]), covisibility, min_covisibility=3)
    assert keep.tolist() == [True, False, True, False, True]
    with pytest.raises(LidarRelocError, match="outside"):
        covisibility_mask(np.array([6]), covisibility, 3)


def test_covisibility_mask_reads_only_the_matched_rows_of_a_stored_array(tmp_path, monkeypatch):
    """A map's covisibility counts are an NpyRows (one count per map point, 159 MB at 10 km): the mask
    reads the rows of the matched points, never the whole file (it did, per view: 0.25 s at 10 km)."""
    from app.io.npyrows import NpyRows

    counts = np.random.default_rng(0).integers(0, 8, 100_000).astype(np.int32)
    np.save(tmp_path / "covisibility.npy", counts)
    stored = NpyRows(tmp_path / "covisibility.npy")
    ids = np.array([99_999, 0, 51_234, 51_235, 7])

    def whole_array(*_args, **_kwargs):
        raise AssertionError("covisibility_mask read the whole array")

    monkeypatch.setattr(NpyRows, "__array__", whole_array)
    assert covisibility_mask(ids, stored, 3).tolist() == (counts[ids] >= 3).tolist()


def test_subpixel_points_lie_on_the_keypoint_rays():
    """A tilted textured plane rendered with splats: the index's point can sit several pixels from a
    keypoint (its disc won the z-buffer); the interpolated position must lie close to where the keypoint's
    ray meets the plane, and much closer than the index's point."""
    camera = PinholeCamera(320, 240, 300.0, 300.0, 159.5, 119.5)
    spacing = 0.05
    u, v = np.meshgrid(np.arange(-4, 4, spacing), np.arange(0, 12, spacing))
    xyz = np.column_stack([u.ravel(), np.full(u.size, 1.5), 1.0 + v.ravel()])  # a road 1.5 m below the camera
    cloud = PointCloud(xyz, np.random.default_rng(0).random(len(xyz)).astype(np.float32))
    projector = MapProjector(cloud)
    render = projector.render_perspective(np.eye(4), camera)
    rng = np.random.default_rng(1)
    keypoints = np.column_stack([rng.uniform(20, 300, 400), rng.uniform(150, 235, 400)])
    ids = lift_to_3d(keypoints, render.point_index, radius_px=2)
    lifted = ids >= 0
    rays = np.column_stack(
        [
            (keypoints[:, 0] - camera.cx) / camera.fx,
            (keypoints[:, 1] - camera.cy) / camera.fy,
            np.ones(len(keypoints)),
        ]
    )
    truth = rays * (1.5 / rays[:, 1])[:, None]  # ray meets y = 1.5
    positions = subpixel_points(
        keypoints, ids, render.point_index, partial(project_to_camera, np.eye(4), camera), xyz, radius_px=4
    )
    index_error = np.linalg.norm(xyz[ids[lifted]] - truth[lifted], axis=1)
    subpixel_error = np.linalg.norm(positions[lifted] - truth[lifted], axis=1)
    assert lifted.mean() > 0.9 and np.isnan(positions[~lifted]).all()
    assert np.median(subpixel_error) < 0.5 * np.median(index_error)
    assert np.median(subpixel_error) < spacing
