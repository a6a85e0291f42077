"""MapProjector panoramas: round trips pixel -> stored point -> pixel, analytic depth, switches, errors."""

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from app.config import ProjectionConfig
from app.errors import PointCloudError, TrajectoryError
from app.geometry import make_pose, transform_points
from app.io.types import PointCloud
from app.projection import MapProjector, project_hec
from app.projection.hec import directions_to_panorama_pixels, face_focal_px, panorama_pixels_to_directions
from app.projection.render import splat_radius_px

FACE = 120  # small faces keep the tests fast; the geometry does not depend on the size
# Footprint ~ the synthetic street's 10 cm grid spacing (the default 3 cm suits 5 cm voxel maps).
CONFIG = ProjectionConfig(face_px=FACE, splat_radius_m=0.12)


def pano_pose(yaw_deg=0.0, roll_deg=0.0, position=(0.3, 0.2, 0.0)):
    return make_pose(Rotation.from_euler("xz", [roll_deg, yaw_deg], degrees=True).as_matrix(), position)


@pytest.fixture(scope="module")
def projector(street_cloud):
    return MapProjector(street_cloud, CONFIG)


def reprojection(projector, panorama, config):
    """Stored points of every valid pixel, projected with the same model: (rows, cols, x, y, radius)."""
    rows, cols = np.nonzero(panorama.point_index >= 0)
    xyz = projector.points_xyz(panorama.point_index[rows, cols])
    local = transform_points(np.linalg.inv(panorama.pose), xyz)
    x, y, valid = directions_to_panorama_pixels(local, config.face_px, hec=config.hec)
    assert valid.all()
    rng = np.linalg.norm(local, axis=1).astype(np.float32)
    radius = splat_radius_px(rng, face_focal_px(config.face_px, config.hec), config)
    return rows, cols, x, y, radius


def wrapped_dx(x, cols, width):
    dx = x - cols
    return (dx + width / 2) % width - width / 2


@pytest.mark.parametrize("hec", [True, False])
def test_pixel_stored_point_lands_back_in_that_pixel(street_cloud, hec):
    # Without splats every pixel's stored point projects into that very pixel.
    config = dataclasses.replace(CONFIG, hec=hec, splat_max_px=0, fill_min_neighbours=0)
    projector = MapProjector(street_cloud, config)
    panorama = projector.project_panorama(pano_pose(yaw_deg=20))
    rows, cols, x, y, _ = reprojection(projector, panorama, config)
    assert rows.size > 0.3 * panorama.point_index.size
    assert np.all(np.abs(wrapped_dx(x, cols, 4 * FACE)) <= 0.5 + 1e-4)
    assert np.all(np.abs(y - rows) <= 0.5 + 1e-4)


@pytest.mark.parametrize("hec", [True, False])
def test_with_splats_the_stored_point_is_within_its_footprint(street_cloud, hec):
    config = dataclasses.replace(CONFIG, hec=hec)
    projector = MapProjector(street_cloud, config)
    panorama = projector.project_panorama(pano_pose(yaw_deg=-35, roll_deg=4))
    rows, cols, x, y, radius = reprojection(projector, panorama, config)
    offset = np.hypot(wrapped_dx(x, cols, 4 * FACE), y - rows)
    assert np.all(offset <= radius + np.sqrt(0.5) + 1e-3)
    assert np.any(radius > 0)  # splats were drawn, so the bound above was exercised


def test_panorama_shapes_dtypes_and_pose(projector):
    pose = pano_pose(yaw_deg=10)
    panorama = projector.project_panorama(pose)
    assert panorama.image.shape == (FACE, 4 * FACE) and panorama.image.dtype == np.uint8
    assert panorama.point_index.shape == (FACE, 4 * FACE) and panorama.point_index.dtype == np.int32
    assert panorama.depth.dtype == np.float32
    np.testing.assert_array_equal(panorama.pose, pose)
    empty = panorama.point_index < 0
    assert np.all(panorama.depth[empty] == 0) and np.all(panorama.depth[~empty] > 0)
    # The street has no ceiling: the sky above the walls is empty, the ground below is covered.
    assert empty[: FACE // 8].mean() > 0.5 and (~empty[-FACE // 4 :]).mean() > 0.8


def test_ground_depth_matches_the_analytic_range(projector):
    # Ground z = -1.7 in the map; pano at z = 0, level: range of the pixel ray (d, with d_z < 0) = 1.7 / -d_z.
    panorama = projector.project_panorama(pano_pose(yaw_deg=0, position=(0.0, 0.0, 0.0)))
    rows, cols = np.nonzero(panorama.point_index >= 0)
    dirs = panorama_pixels_to_directions(cols.astype(float), rows.astype(float), FACE)
    steep = dirs[:, 2] < -np.sin(np.radians(25))  # well below the walls' foot, only ground is seen
    rows, cols, dirs = rows[steep], cols[steep], dirs[steep]
    analytic = 1.7 / -dirs[:, 2]
    depth = panorama.depth[rows, cols]
    # The nearest point covering the pixel is within (r + 0.71) px of it: at grazing angle alpha that shifts
    # the range by at most (r + 0.71) / f * range / tan(alpha).
    radius = splat_radius_px(depth, face_focal_px(FACE), CONFIG)
    tan_alpha = -dirs[:, 2] / np.hypot(dirs[:, 0], dirs[:, 1])
    tolerance = (radius + 0.71 + 1.0) / face_focal_px(FACE) * depth / tan_alpha + 1e-3
    assert steep.sum() > 1000
    assert np.all(np.abs(depth - analytic) <= tolerance)
    assert np.median(np.abs(depth - analytic) / analytic) < 0.05


def test_tilted_pose_is_kept(projector):
    # A pano rolled 10 deg sees the horizon tilted: the wall foot rows differ between the left and right
    # faces.
    level = projector.project_panorama(pano_pose(roll_deg=0, position=(0, 0, 0)))
    rolled = projector.project_panorama(pano_pose(roll_deg=10, position=(0, 0, 0)))
    assert not np.array_equal(level.point_index, rolled.point_index)
    # Same pixel, same ray in the map frame: the rolled panorama's points lie on its rolled rays.
    rows, cols, x, y, radius = reprojection(projector, rolled, CONFIG)
    assert np.all(np.hypot(wrapped_dx(x, cols, 4 * FACE), y - rows) <= radius + np.sqrt(0.5) + 1e-3)


def test_points_beyond_the_radius_are_not_projected(street_cloud):
    config = dataclasses.replace(CONFIG, radius_m=6.0)
    projector = MapProjector(street_cloud, config)
    panorama = projector.project_panorama(pano_pose(position=(0, 0, 0)))
    xyz = projector.points_xyz(panorama.point_index[panorama.point_index >= 0])
    assert np.linalg.norm(xyz, axis=1).max() <= 6.0 + 1e-5
    assert panorama.depth.max() <= 6.0 + 1e-5


def test_project_hec_on_local_points_matches_the_projector(projector, street_cloud):
    pose = pano_pose(yaw_deg=30)
    panorama = projector.project_panorama(pose)
    local = transform_points(np.linalg.inv(pose), street_cloud.xyz)
    raster = project_hec(local, projector.intensity, CONFIG)
    index = raster.index  # indexes the input points, here the whole cloud
    np.testing.assert_array_equal(index >= 0, panorama.point_index >= 0)
    # Same nearest points, up to float32 rounding (pixel centres at .5 boundaries, exact depth ties of the
    # grid).
    assert np.mean(np.abs(raster.depth - panorama.depth) < 1e-4) > 0.995
    assert np.mean(index == panorama.point_index) > 0.99


def test_equalization_and_clahe_switches(street_cloud):
    raw = MapProjector(street_cloud, dataclasses.replace(CONFIG, equalization=False, clahe=False))
    eq = MapProjector(street_cloud, dataclasses.replace(CONFIG, clahe=False))
    assert raw.intensity.min() == 0.0 and raw.intensity.max() == 1.0
    # Rank equalization makes the intensities uniform: mean 0.5 whatever the input distribution.
    skewed = PointCloud(street_cloud.xyz, street_cloud.intensity**4)
    assert MapProjector(skewed, CONFIG).intensity.mean() == pytest.approx(0.5, abs=1e-3)
    pose = pano_pose()
    a, b = raw.project_panorama(pose), eq.project_panorama(pose)
    np.testing.assert_array_equal(a.point_index, b.point_index)  # switches change values, not geometry
    clahe = MapProjector(street_cloud, CONFIG).project_panorama(pose)
    assert not np.array_equal(clahe.image, b.image)


def test_with_config_reuses_the_prepared_map(projector):
    other = projector.with_config(dataclasses.replace(CONFIG, soft_zbuffer=False))
    assert other.intensity is projector.intensity and other.config.soft_zbuffer is False
    assert projector.config.soft_zbuffer is True


def test_points_xyz_marks_empty_pixels(projector, street_cloud):
    xyz = projector.points_xyz(np.array([0, -1, 5]))
    np.testing.assert_array_equal(xyz[0], street_cloud.xyz[0])
    assert np.all(np.isnan(xyz[1]))


def test_bad_inputs_are_typed_errors(street_cloud, projector):
    with pytest.raises(PointCloudError, match="empty"):
        MapProjector(PointCloud(np.zeros((0, 3)), np.zeros(0, np.float32), source="e.pcd"))
    bad = street_cloud.xyz.copy()
    bad[3, 1] = np.nan
    with pytest.raises(PointCloudError, match="NaN"):
        MapProjector(PointCloud(bad, street_cloud.intensity, source="n.pcd"))
    with pytest.raises(PointCloudError, match="intensit"):
        MapProjector(PointCloud(street_cloud.xyz, street_cloud.intensity[:-1], source="i.pcd"))
    pose = pano_pose()
    pose[0, 0] = np.inf
    with pytest.raises(TrajectoryError):
        projector.project_panorama(pose)
    with pytest.raises(TrajectoryError):
        projector.project_panorama(np.eye(3))
    with pytest.raises(TrajectoryError):
        projector.project_panorama(np.diag([1.0, 1.0, -1.0, 1.0]))


def test_block_size_does_not_change_the_result(projector, monkeypatch):
    from app.projection import render

    pose = pano_pose(yaw_deg=50)
    whole = projector.project_panorama(pose)
    monkeypatch.setattr(render, "BLOCK", 997)  # many blocks, with a ragged last one
    blocked = projector.project_panorama(pose)
    np.testing.assert_array_equal(blocked.point_index, whole.point_index)
    np.testing.assert_array_equal(blocked.image, whole.image)
    np.testing.assert_array_equal(blocked.depth, whole.depth)


@pytest.mark.parametrize("hec", [True, False])
def test_a_window_render_shows_the_full_panoramas_pixels_in_its_columns(street_cloud, hec):
    from app.projection.panorama import exact_render_span
    from app.retrieval.windows import crop_window

    config = dataclasses.replace(CONFIG, hec=hec)
    projector = MapProjector(street_cloud, config)
    pose = pano_pose(yaw_deg=20, roll_deg=2)
    full = projector.project_panorama(pose)
    width = 4 * FACE
    # Windows inside one face, across faces, across the panorama's seam, and wider than a face.
    for x0, n in [(0, 60), (45, 108), (100, 108), (200, 30), (430, 108), (470, 40), (350, 150)]:
        window = projector.project_panorama(pose, (x0, n))
        assert exact_render_span((x0, n), config) is not None  # a real window render, not the fallback
        np.testing.assert_array_equal(crop_window(window.image, x0, n), crop_window(full.image, x0, n))
        np.testing.assert_array_equal(
            crop_window(window.point_index, x0, n), crop_window(full.point_index, x0, n)
        )
        assert (crop_window(window.point_index, x0, n) >= 0).mean() > 0.2  # the street is in view
        # ... and the render did skip the rest: columns far from the window are empty.
        far = crop_window(window.point_index, x0 + n + width // 4, width // 8)
        assert (far < 0).all()
    assert exact_render_span((0, 3 * FACE), config) is None  # over half the panorama: rendered whole
    np.testing.assert_array_equal(projector.project_panorama(pose, (0, 3 * FACE)).image, full.image)
