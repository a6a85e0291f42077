"""PnP against known poses: exact, noisy with 40 % outliers, distorted; covariance against the truth."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from pose_scenes import KITTI_LIKE, level_camera, make_scene
from scipy.spatial.transform import Rotation

from app.config import LocalizationConfig
from app.errors import CameraError, LidarRelocError
from app.geometry import pose_error
from app.io.types import PinholeCamera
from app.localization.pnp import (
    SOLVERS,
    estimate_pose,
    iterations_to_find,
    level_consensus,
    pose_covariance,
    project_points,
    reprojection_jacobian,
    undistort_points,
    upright_world,
)

DISTORTED = replace(KITTI_LIKE, distortion=(-0.37, 0.20, 0.001, -0.002, -0.07))


@pytest.mark.parametrize("solver", SOLVERS)
def test_exact_correspondences_recover_the_pose(solver):
    scene = make_scene(n=60, seed=1)
    result = estimate_pose(scene.points_2d, scene.points_3d, scene.camera, LocalizationConfig(solver=solver))
    assert result.success
    dt, dr = pose_error(result.T_map_camera, scene.T_map_camera)
    assert dt < 1e-5 and dr < 1e-4
    assert result.inlier_mask.all()
    assert result.median_inlier_error_px < 1e-4


@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize("seed", [2, 3])
def test_noisy_correspondences_with_40_percent_outliers(solver, seed):
    scene = make_scene(n=300, noise_px=1.0, outlier_frac=0.4, seed=seed)
    result = estimate_pose(scene.points_2d, scene.points_3d, scene.camera, LocalizationConfig(solver=solver))
    assert result.success
    dt, dr = pose_error(result.T_map_camera, scene.T_map_camera)
    assert dt < 0.10 and dr < 0.2, (dt, dr)
    # The inlier set is (nearly) the true one: true inliers kept, random pixels rejected.
    assert result.inlier_mask[~scene.is_outlier].mean() > 0.95
    assert result.inlier_mask[scene.is_outlier].mean() < 0.05
    assert 0.5 < result.inlier_ratio < 0.7


def test_iterations_to_find_a_consensus_follow_the_ransac_formula():
    # 150 of 700: P(3 inliers) = (3/14)^3; log(1e-4) / log(1 - (3/14)^3) = 931.6
    assert iterations_to_find(150, 700, 0.9999) == 932
    assert iterations_to_find(700, 700, 0.9999) == 1
    assert iterations_to_find(0, 700, 0.9999) > 10**9
    counts = [iterations_to_find(k, 1000, 0.9999) for k in (50, 100, 200, 400)]
    assert counts == sorted(counts, reverse=True) and counts[0] > 10000 > counts[-1]


@pytest.mark.parametrize("solver", SOLVERS)
def test_seeking_a_consensus_bounds_ransac_to_what_finding_it_needs(solver):
    # 15 % inliers: P(an all-inlier sample) ~ 0.0034 per iteration.
    scene = make_scene(n=1000, noise_px=0.5, outlier_frac=0.85, seed=5)
    config = LocalizationConfig(solver=solver)
    true_inliers = int((~scene.is_outlier).sum())
    sought = estimate_pose(
        scene.points_2d, scene.points_3d, scene.camera, config, seek_inliers=int(0.8 * true_inliers)
    )
    dt, dr = pose_error(sought.T_map_camera, scene.T_map_camera)
    assert sought.success and dt < 0.1 and dr < 0.2, (dt, dr)
    assert sought.inlier_mask[~scene.is_outlier].mean() > 0.95
    if solver == "poselib":  # seeded; OpenCV's USAC draws from a global RNG and may run past one iteration
        # Seeking a consensus of every correspondence allows one iteration: the bound is applied.
        hopeless = estimate_pose(scene.points_2d, scene.points_3d, scene.camera, config, seek_inliers=1000)
        assert hopeless.n_inliers < 0.5 * true_inliers


@pytest.mark.parametrize("solver", SOLVERS)
def test_distortion_is_removed_before_pnp(solver):
    scene = make_scene(n=200, noise_px=0.3, outlier_frac=0.2, seed=4, camera=DISTORTED)
    config = LocalizationConfig(solver=solver)
    result = estimate_pose(scene.points_2d, scene.points_3d, DISTORTED, config)
    dt, dr = pose_error(result.T_map_camera, scene.T_map_camera)
    assert result.success and dt < 0.05 and dr < 0.1, (dt, dr)
    # The same pixels read as an undistorted camera give a clearly worse pose: the test can fail.
    ignored = estimate_pose(scene.points_2d, scene.points_3d, KITTI_LIKE, config)
    wrong = pose_error(ignored.T_map_camera, scene.T_map_camera) if ignored.success else (np.inf, np.inf)
    assert wrong[0] > 5 * dt or wrong[1] > 5 * dr or ignored.n_inliers < 0.8 * result.n_inliers


def test_undistort_points_inverts_opencv_projection():
    scene = make_scene(n=50, seed=5, camera=DISTORTED)
    ideal = undistort_points(scene.points_2d, DISTORTED)
    pinhole, _ = project_points(scene.T_map_camera, scene.points_3d, DISTORTED.K)
    assert np.abs(ideal - pinhole).max() < 1e-3


def test_jacobian_matches_finite_differences():
    scene = make_scene(n=20, seed=6)
    analytic = reprojection_jacobian(scene.T_map_camera, scene.points_3d, KITTI_LIKE.K)
    numeric = np.zeros_like(analytic)
    step = 1e-6
    for k in range(6):
        delta = np.zeros(6)
        delta[k] = step
        perturbed = scene.T_map_camera.copy()
        perturbed[:3, 3] += delta[:3]
        perturbed[:3, :3] = Rotation.from_rotvec(delta[3:]).as_matrix() @ perturbed[:3, :3]
        plus, _ = project_points(perturbed, scene.points_3d, KITTI_LIKE.K)
        base, _ = project_points(scene.T_map_camera, scene.points_3d, KITTI_LIKE.K)
        numeric[:, :, k] = (plus - base) / step
    assert np.allclose(analytic, numeric, rtol=1e-4, atol=1e-3)


def test_covariance_predicts_the_spread_of_repeated_estimates():
    """Same geometry, fresh pixel noise each trial: the empirical covariance of the estimated position and
    rotation must agree with the predicted one within a factor of two per axis."""
    base = make_scene(n=150, seed=7)
    rng = np.random.default_rng(8)
    noise_px, estimates, predicted = 2.0, [], []
    config = LocalizationConfig(solver="poselib")
    for _ in range(60):
        observed = base.points_2d + rng.normal(0, noise_px, base.points_2d.shape)
        result = estimate_pose(observed, base.points_3d, KITTI_LIKE, config)
        delta_rot = Rotation.from_matrix(
            result.T_map_camera[:3, :3] @ base.T_map_camera[:3, :3].T
        ).as_rotvec()
        estimates.append(np.concatenate([result.T_map_camera[:3, 3] - base.T_map_camera[:3, 3], delta_rot]))
        predicted.append(np.sqrt(np.diag(result.covariance)))
    empirical = np.std(np.array(estimates), axis=0)
    ratio = empirical / np.mean(predicted, axis=0)
    assert np.all((ratio > 0.5) & (ratio < 2.0)), ratio


def test_covariance_is_none_for_too_few_points():
    scene = make_scene(n=3, seed=9)
    assert pose_covariance(scene.T_map_camera, scene.points_2d, scene.points_3d, KITTI_LIKE.K) is None


def test_too_few_correspondences_fail_without_raising():
    scene = make_scene(n=3, seed=10)
    result = estimate_pose(scene.points_2d, scene.points_3d, KITTI_LIKE)
    assert not result.success and result.T_map_camera is None and result.inlier_mask.shape == (3,)


def test_random_correspondences_do_not_give_a_confident_pose():
    scene = make_scene(n=300, outlier_frac=1.0, seed=11)
    result = estimate_pose(scene.points_2d, scene.points_3d, KITTI_LIKE)
    assert result.n_inliers < LocalizationConfig().min_inliers


def test_bad_inputs_raise_typed_errors():
    scene = make_scene(n=10, seed=12)
    with pytest.raises(CameraError, match="focal"):
        estimate_pose(scene.points_2d, scene.points_3d, PinholeCamera(100, 100, 0.0, 1.0, 50, 50))
    with pytest.raises(CameraError, match="distortion"):
        estimate_pose(scene.points_2d, scene.points_3d, replace(KITTI_LIKE, distortion=(0.1, 0.2, 0.3)))
    with pytest.raises(LidarRelocError, match="expected"):
        estimate_pose(scene.points_2d[:5], scene.points_3d, KITTI_LIKE)
    with pytest.raises(LidarRelocError, match="NaN"):
        estimate_pose(np.full((10, 2), np.nan), scene.points_3d, KITTI_LIKE)
    with pytest.raises(LidarRelocError, match="solver"):
        estimate_pose(scene.points_2d, scene.points_3d, KITTI_LIKE, LocalizationConfig(solver="magic"))


# ---- the level-camera consensus (upright_threshold_deg) ----------------------------------------------------
UP = np.array([0.0, 0.0, 1.0])
UPRIGHT = LocalizationConfig(upright_threshold_deg=1.5)


def test_the_upright_world_has_minus_up_as_its_y_axis():
    for up in (UP, np.array([0.1, -0.2, 0.97]), np.array([1.0, 0.0, 0.0])):
        world = upright_world(up)
        np.testing.assert_allclose(world @ world.T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(world[1], -up / np.linalg.norm(up), atol=1e-12)
        assert np.linalg.det(world) == pytest.approx(1.0)


@pytest.mark.parametrize("tilt_deg", [0.0, 1.0])
def test_a_nearly_level_camera_is_found_among_95_percent_outliers(tilt_deg):
    """At cross-modal inlier ratios (5 %), the 2-point level hypotheses find the camera; the final pose is
    the 6-DoF one (its tilt included), not the level hypothesis."""
    T = level_camera(30.0, tilt_deg, np.array([5.0, -3.0, 1.7]))
    scene = make_scene(n=600, noise_px=0.5, outlier_frac=0.95, seed=4, T_map_camera=T)
    result = estimate_pose(scene.points_2d, scene.points_3d, scene.camera, UPRIGHT, up=UP)
    assert result.success
    dt, dr = pose_error(result.T_map_camera, T)
    assert dt < 0.15 and dr < 0.1, (dt, dr)
    assert result.inlier_mask[~scene.is_outlier].mean() > 0.9
    assert result.inlier_mask[scene.is_outlier].mean() < 0.02


def test_the_level_consensus_holds_a_level_camera_s_matches_and_few_of_a_tilted_one_s():
    """The consensus is what a level camera explains within upright_threshold_deg: nearly all true matches
    of a camera 1 deg off level, under a third of one pitched 10 deg (for such cameras: None, P3P on all)."""
    for tilt_deg, at_least, at_most in ((1.0, 0.9, 1.0), (10.0, 0.0, 0.33)):
        T = level_camera(-60.0, tilt_deg, np.array([0.0, 2.0, 1.5]))
        scene = make_scene(n=300, noise_px=0.5, outlier_frac=0.5, seed=8, T_map_camera=T)
        ideal = undistort_points(scene.points_2d, scene.camera)
        kept = np.zeros(len(ideal), bool)
        kept[level_consensus(ideal, scene.points_3d, scene.camera, UP, UPRIGHT)] = True
        assert at_least <= kept[~scene.is_outlier].mean() <= at_most, tilt_deg
        assert kept[scene.is_outlier].mean() < 0.05
    result = estimate_pose(scene.points_2d, scene.points_3d, scene.camera, LocalizationConfig(), up=UP)
    dt, dr = pose_error(result.T_map_camera, T)
    assert result.success and dt < 0.1 and dr < 0.2, (dt, dr)
    assert result.inlier_mask[~scene.is_outlier].mean() > 0.95


def test_iterations_to_find_a_level_consensus_use_two_point_samples():
    # 150 of 700, 2-point samples: log(1e-4) / log(1 - (3/14)^2) = 195.9
    assert iterations_to_find(150, 700, 0.9999, sample=2) == 196
