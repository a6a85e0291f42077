"""Dense NMI refinement on constructed inputs with known answers.

The query is a render of a textured street map at a known pose (render vs render: the method's assumption
holds exactly); the refiner starts from a known offset and must come back to the true pose, and it must
not move a pose that is already right.
"""

from __future__ import annotations

import numpy as np
import pytest
from pose_scenes import street_cloud
from scipy.spatial.transform import Rotation

from app.errors import CameraError
from app.geometry import make_pose, pose_error
from app.io.types import PinholeCamera
from app.projection.panorama import MapProjector
from research.config import DenseRefineConfig
from research.dense import DenseNMIRefiner, fit_ground_plane, ground_frame, image_nmi, perturbed_pose

CAMERA = PinholeCamera(width=320, height=100, fx=160.0, fy=160.0, cx=159.5, cy=49.5)
R_MAP_CAMERA = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # level, looking along +x
# Time box far above what the search needs, so that the result does not depend on the machine's load.
CONFIG = DenseRefineConfig(scales=(0.5, 1.0), time_budget_s=60.0)


@pytest.fixture(scope="module")
def street():
    projector = MapProjector(street_cloud(length_m=40.0, half_width_m=6.0))
    truth = make_pose(R_MAP_CAMERA, np.array([-8.0, 0.5, 1.65]))
    query = projector.render_perspective(truth, CAMERA).image
    return projector, truth, query


def _offset(
    truth: np.ndarray,
    along_m: float,
    lateral_m: float,
    yaw_deg: float,
    up_m: float = 0.0,
    pitch_deg: float = 0.0,
) -> np.ndarray:
    """The true pose moved in the map frame (x along the street, z up) and turned about its own centre."""
    rotation = Rotation.from_euler("zy", [yaw_deg, pitch_deg], degrees=True).as_matrix()
    moved = truth.copy()
    moved[:3, :3] = rotation @ truth[:3, :3]
    moved[:3, 3] += [along_m, lateral_m, up_m]
    return moved


def test_nmi_is_2_for_a_monotone_copy_and_near_1_for_independent_images():
    rng = np.random.default_rng(0)
    a = rng.random((60, 80)).astype(np.float32)
    mask = np.ones(a.shape, bool)
    assert image_nmi(a, a**3, mask) == pytest.approx(2.0, abs=1e-6)
    assert image_nmi(a, rng.random(a.shape).astype(np.float32), mask) < 1.05


def test_ground_plane_fit_recovers_a_tilted_plane_among_clutter():
    rng = np.random.default_rng(1)
    normal = Rotation.from_euler("x", 3.0, degrees=True).apply([0.0, 0.0, 1.0])
    in_plane = rng.uniform(-6, 6, (3000, 2))
    basis = np.linalg.svd(normal[None])[2][1:]  # two unit vectors orthogonal to the normal
    ground = in_plane @ basis + rng.normal(0, 0.01, (3000, 1)) * normal
    clutter = rng.uniform([-6, -6, 0.2], [6, 6, 2.0], (600, 3))  # kerbs, cars, bushes above the road
    fitted_normal, centre = fit_ground_plane(np.vstack([ground, clutter]), np.array([0.0, 0.0, 1.0]))
    assert np.degrees(np.arccos(np.clip(fitted_normal @ normal, -1, 1))) < 0.2
    assert abs((centre - 0.0) @ normal) < 0.02
    assert fit_ground_plane(ground[:10], np.array([0.0, 0.0, 1.0])) is None


def test_ground_frame_moves_along_the_plane_and_keeps_the_height():
    truth = make_pose(R_MAP_CAMERA, np.array([1.0, 2.0, 1.65]))
    T_map_ground = ground_frame(truth, np.array([0.0, 0.0, 1.0]))
    T_ground_camera = np.linalg.inv(T_map_ground) @ truth
    moved = perturbed_pose(T_map_ground, T_ground_camera, np.array([0.5, 0.0, 0.0, 0.0, 0.0, 10.0]))
    # +x of the ground frame is the camera's forward axis (map +x here); yaw turns about the plane normal.
    np.testing.assert_allclose(moved[:3, 3], [1.5, 2.0, 1.65], atol=1e-9)
    assert pose_error(moved, truth)[1] == pytest.approx(10.0, abs=1e-6)
    np.testing.assert_allclose(moved[:3, 1], truth[:3, 1], atol=1e-9)  # camera "down" stays down


@pytest.mark.parametrize("along_m, lateral_m, yaw_deg", [(0.6, 0.2, 2.0), (-0.9, -0.3, -3.0)])
def test_refiner_recovers_a_known_offset_on_a_render_vs_render_pair(street, along_m, lateral_m, yaw_deg):
    projector, truth, query = street
    start = _offset(truth, along_m, lateral_m, yaw_deg)
    report = DenseNMIRefiner(projector, CONFIG).refine_detailed(start, query, CAMERA)
    assert report.T_map_camera is not None, report.reason
    error_m, error_deg = pose_error(report.T_map_camera, truth)
    assert error_m < 0.05 and error_deg < 0.2, (error_m, error_deg)
    assert report.nmi_refined > report.nmi_start


def test_unconstrained_search_also_recovers_height_and_pitch(street):
    projector, truth, query = street
    start = _offset(truth, 0.3, 0.0, 1.0, up_m=0.15, pitch_deg=1.5)
    config = DenseRefineConfig(scales=(0.5, 1.0), time_budget_s=60.0, ground_constrained=False)
    report = DenseNMIRefiner(projector, config).refine_detailed(start, query, CAMERA)
    assert report.T_map_camera is not None, report.reason
    error_m, error_deg = pose_error(report.T_map_camera, truth)
    assert error_m < 0.05 and error_deg < 0.2, (error_m, error_deg)


def test_refiner_keeps_a_pose_that_is_already_right(street):
    projector, truth, query = street
    refiner = DenseNMIRefiner(projector, CONFIG)
    assert refiner.refine(truth, query, CAMERA) is None
    assert "gain" in refiner.last_report.reason


def test_refiner_rejects_an_image_of_the_wrong_size(street):
    projector, truth, query = street
    with pytest.raises(CameraError, match="320x100"):
        DenseNMIRefiner(projector, CONFIG).refine(truth, query[:, :200], CAMERA)


def test_heading_sweep_finds_the_viewing_direction_all_around(street):
    projector, truth, query = street
    backwards = _offset(truth, 0.0, 0.0, 180.0)
    sweep = DenseNMIRefiner(projector, CONFIG).heading_sweep(backwards, query, CAMERA, n_headings=24)
    assert len(sweep) == 24 and sweep[0][0] >= sweep[-1][0]
    assert pose_error(sweep[0][1], truth)[1] < 1.0  # the grid contains the true heading (15 deg steps)
    np.testing.assert_allclose(sweep[0][1][:3, 3], truth[:3, 3], atol=1e-9)  # turned in place
