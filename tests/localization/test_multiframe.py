"""Multi-frame queries: generalized-camera PnP on constructed rigs, and the Relocalizer over a street map."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from pose_scenes import KITTI_LIKE, street_database
from scipy.spatial.transform import Rotation

from app.config import LocalizationConfig
from app.errors import LidarRelocError
from app.features.classical import OpenCVBackend
from app.geometry import invert_pose, make_pose, pose_error, transform_points
from app.io.types import PinholeCamera
from app.localization.multiframe import (
    QueryFrame,
    RigPnPResult,
    estimate_rig_pose,
    frame_prior,
    relocalize_frames,
    rig_gate_decision,
)
from app.localization.pipeline import Correspondences, Relocalizer, gate_decision
from app.localization.views import level_camera_pose
from app.types import PosePrior, Reason

CAMERA = PinholeCamera(800, 300, 450.0, 450.0, 399.5, 149.5)


def _frame_correspondences(T_map_camera: np.ndarray, n: int, outliers: float, rng) -> Correspondences:
    camera = KITTI_LIKE
    pixels = np.column_stack([rng.uniform(0, camera.width, n), rng.uniform(0, camera.height, n)])
    rays = np.column_stack([(pixels - [camera.cx, camera.cy]) / [camera.fx, camera.fy], np.ones(n)])
    points = transform_points(T_map_camera, rays * rng.uniform(4, 40, n)[:, None])
    observed = pixels + rng.normal(0, 0.5, pixels.shape)
    bad = rng.uniform(size=n) < outliers
    observed[bad] = np.column_stack(
        [rng.uniform(0, camera.width, bad.sum()), rng.uniform(0, camera.height, bad.sum())]
    )
    return Correspondences(observed, np.arange(n), points)


def test_rig_pose_from_three_frames_with_outliers():
    rng = np.random.default_rng(4)
    T_map_ref = make_pose(Rotation.from_rotvec([0.1, -0.4, 0.05]).as_matrix(), [12.0, -3.0, 1.5])
    # The later frames 2 and 4 m behind along the optical axis, turned by a few degrees.
    T_ref = [np.eye(4)] + [
        make_pose(Rotation.from_rotvec([0, 0.05 * k, 0]).as_matrix(), [0.1 * k, 0, -2.0 * k]) for k in (1, 2)
    ]
    frames = [_frame_correspondences(T_map_ref @ T, 60, 0.6, rng) for T in T_ref]
    rig = estimate_rig_pose(frames, [KITTI_LIKE] * 3, T_ref, LocalizationConfig())
    assert rig.success
    dt, dr = pose_error(rig.T_map_ref, T_map_ref)
    assert dt < 0.05 and dr < 0.1, (dt, dr)
    assert all(mask.sum() >= 15 for mask in rig.inlier_masks)  # every frame contributes (~24 true each)
    # Wrong relative poses (the later frames claimed 5 m to either side): no pose explains them all.
    wrong = [
        T_ref[0],
        T_ref[1] @ make_pose(np.eye(3), [5.0, 0, 0]),
        T_ref[2] @ make_pose(np.eye(3), [-5.0, 0, 0]),
    ]
    misled = estimate_rig_pose(frames, [KITTI_LIKE] * 3, wrong, LocalizationConfig())
    assert misled.n_inliers < 0.5 * rig.n_inliers


def test_a_start_pose_bounds_the_joint_ransac_and_it_still_finds_the_true_pose():
    """Three frames at 5 % inliers each: unseeded, one RANSAC iteration finds nothing; started from this
    frame's own pose (0.1 m, 0.3 deg off), one iteration is enough and LM brings it to the truth."""
    rng = np.random.default_rng(11)
    T_map_ref = make_pose(Rotation.from_rotvec([0.1, -0.4, 0.05]).as_matrix(), [12.0, -3.0, 1.5])
    T_ref = [np.eye(4)] + [make_pose(np.eye(3), [0.0, 0.0, -2.0 * k]) for k in (1, 2)]
    frames = [_frame_correspondences(T_map_ref @ T, 600, 0.95, rng) for T in T_ref]
    one = replace(LocalizationConfig(), ransac_max_iterations=1, rig_seeded_iterations=1)
    unseeded = estimate_rig_pose(frames, [KITTI_LIKE] * 3, T_ref, one)
    assert not unseeded.success or pose_error(unseeded.T_map_ref, T_map_ref)[0] > 1.0
    start = T_map_ref @ make_pose(Rotation.from_rotvec([0, np.radians(0.3), 0]).as_matrix(), [0.1, 0, 0])
    seeded = estimate_rig_pose(frames, [KITTI_LIKE] * 3, T_ref, one, initial_T_map_ref=start)
    assert seeded.success
    dt, dr = pose_error(seeded.T_map_ref, T_map_ref)
    assert dt < 0.05 and dr < 0.1, (dt, dr)
    assert all(mask.sum() >= 15 for mask in seeded.inlier_masks)  # ~30 true inliers per frame


def _three_frames() -> tuple[np.ndarray, list[np.ndarray]]:
    T_map_ref = make_pose(Rotation.from_rotvec([0.05, -0.3, 0.02]).as_matrix(), [4.0, 7.0, 1.2])
    T_ref = [np.eye(4)] + [make_pose(np.eye(3), [0.0, 0.0, -2.0 * k]) for k in (1, 2)]
    return T_map_ref, T_ref


def test_frames_that_matched_nothing_do_not_dilute_the_gate():
    """One frame matched well (40 % of 300), two matched nothing (800 random pixels each): the joint ratio
    falls under min_inlier_ratio, the supporting frame's does not, and the pose is the true one."""
    rng = np.random.default_rng(7)
    T_map_ref, T_ref = _three_frames()
    config = LocalizationConfig()
    frames = [_frame_correspondences(T_map_ref, 300, 0.6, rng)] + [
        _frame_correspondences(T_map_ref @ T, 800, 1.0, rng) for T in T_ref[1:]
    ]
    rig = estimate_rig_pose(frames, [KITTI_LIKE] * 3, T_ref, config)
    dt, dr = pose_error(rig.T_map_ref, T_map_ref)
    assert rig.success and dt < 0.05 and dr < 0.1, (dt, dr)
    joint_ratio = rig.n_inliers / rig.n_correspondences
    assert joint_ratio < config.min_inlier_ratio
    assert gate_decision(rig.n_inliers, joint_ratio, rig.n_correspondences, config, None)[0] is not None
    assert rig_gate_decision(rig, config, None)[0] is None


def test_a_pose_weakly_explained_in_every_frame_is_refused():
    """8 % inliers in each of three frames: more than min_inliers together, but no frame shows the
    single-frame ratio, so the right pose is still not enough evidence."""
    rng = np.random.default_rng(8)
    T_map_ref, T_ref = _three_frames()
    config = LocalizationConfig()
    frames = [_frame_correspondences(T_map_ref @ T, 500, 0.92, rng) for T in T_ref]
    rig = estimate_rig_pose(frames, [KITTI_LIKE] * 3, T_ref, config)
    dt, dr = pose_error(rig.T_map_ref, T_map_ref)
    assert rig.success and dt < 0.1 and dr < 0.2, (dt, dr)
    assert rig.n_inliers >= config.min_inliers
    assert all(mask.mean() < config.min_inlier_ratio for mask in rig.inlier_masks)
    assert rig_gate_decision(rig, config, None)[0] is Reason.too_few_inliers


def _rig_with(inliers_of_total: list[tuple[int, int]]) -> RigPnPResult:
    masks = [np.arange(total) < inliers for inliers, total in inliers_of_total]
    return RigPnPResult(True, np.eye(4), masks, [np.zeros(len(m)) for m in masks])


def test_joined_frames_need_the_joint_inlier_floor():
    """140 joint inliers over two frames pass the single-frame gate (50 inliers, supporting ratio 0.33) but
    not a multi-frame floor of 150; 160 pass both; one frame's 140 stay under the single-frame gate alone, and
    the supporting ratio still refuses (off by default: LocalizationConfig.min_joint_inliers = 0)."""
    config = replace(LocalizationConfig(), min_joint_inliers=150)
    weak, strong = _rig_with([(100, 300), (40, 200)]), _rig_with([(120, 300), (40, 200)])
    assert rig_gate_decision(weak, replace(config, min_joint_inliers=0), None)[0] is None
    assert rig_gate_decision(weak, config, None)[0] is Reason.too_few_inliers
    assert rig_gate_decision(strong, config, None)[0] is None
    alone = _rig_with([(140, 300), (0, 0), (0, 0)])  # the earlier frames brought no correspondences
    assert rig_gate_decision(alone, config, None)[0] is None
    assert rig_gate_decision(_rig_with([(140, 2000), (10, 200)]), config, None)[0] is Reason.too_few_inliers


def test_frame_prior_grows_with_the_motion():
    prior = PosePrior(np.zeros(3), radius_m=10.0, heading_deg=30.0, heading_tolerance_deg=20.0)
    T = make_pose(Rotation.from_rotvec([0, np.radians(12), 0]).as_matrix(), [0.0, 0.0, -3.0])
    widened = frame_prior(prior, T)
    assert widened.radius_m == pytest.approx(13.0) and widened.heading_tolerance_deg == pytest.approx(32.0)
    assert widened.heading_deg == 30.0 and frame_prior(None, T) is None


@pytest.fixture(scope="module")
def street_db(tmp_path_factory):
    return street_database(tmp_path_factory.mktemp("db") / "street")


def _drive(db, positions) -> tuple[list[QueryFrame], list[np.ndarray]]:
    truths = [level_camera_pose(make_pose(np.eye(3), p), np.array([1.0, 0.05, 0.0])) for p in positions]
    images = [db.projector().render_perspective(T, CAMERA).image for T in truths]
    return [
        QueryFrame(image, CAMERA, invert_pose(truths[0]) @ T) for image, T in zip(images, truths, strict=True)
    ], truths


def test_frames_too_weak_alone_pass_the_gate_together(street_db):
    """Renders of the map from three poses 1 m apart. With the inlier gate set above what any single frame
    reaches, each frame alone is too_few_inliers and the three together are localized at the true pose."""
    frames, truths = _drive(street_db, [[1.5, 0.3, 1.6], [0.5, 0.3, 1.6], [-0.5, 0.3, 1.6]])
    plain = Relocalizer(street_db, OpenCVBackend("sift"))
    singles = [plain.relocalize(f.image, CAMERA) for f in frames]
    assert all(s.localized for s in singles)
    gate = int(1.3 * max(s.inliers for s in singles))
    strict = Relocalizer(
        street_db, OpenCVBackend("sift"), replace(plain.config, min_inliers=gate, min_inlier_ratio=0.05)
    )
    for frame in frames:
        alone = strict.relocalize(frame.image, CAMERA)
        assert alone.reason in (Reason.too_few_matches, Reason.too_few_inliers), alone.reason
    joint = relocalize_frames(strict, frames)
    assert joint.localized, joint.reason
    assert joint.inliers >= gate
    # Each frame's share of the joint inliers: all three carry some, none alone reaches the gate.
    assert joint.frame_inliers is not None and len(joint.frame_inliers) == 3
    assert sum(joint.frame_inliers) == joint.inliers and all(0 < n < gate for n in joint.frame_inliers)
    dt, dr = pose_error(joint.T_map_camera, truths[0])
    assert dt < 0.1 and dr < 0.5, (dt, dr)
    assert joint.covariance is not None and np.all(np.linalg.eigvalsh(joint.covariance) > 0)
    assert "total" in joint.timings_ms and len({c.panorama_id for c in joint.candidates}) == len(
        joint.candidates
    )
    # One frame is the single-image answer.
    one = relocalize_frames(plain, frames[:1])
    assert one.inliers == singles[0].inliers and one.frame_inliers is None


def test_frames_matched_earlier_are_solved_from_their_cached_traces(street_db):
    """A streaming client's cache: each frame's traces from its own relocalization. The joint answer is the
    one that matching every frame again gives, and a cached frame's image is not looked at (blank here)."""
    frames, truths = _drive(street_db, [[1.5, 0.3, 1.6], [0.5, 0.3, 1.6], [-0.5, 0.3, 1.6]])
    relocalizer = Relocalizer(street_db, OpenCVBackend("sift"))
    again = relocalize_frames(relocalizer, frames)
    cached = []
    for k, frame in enumerate(frames):
        _, _, trace = relocalizer.relocalize_detailed(frame.image, CAMERA, None)
        image = frame.image if k == 0 else np.zeros_like(frame.image)
        cached.append(replace(frame, image=image, matched=trace.rounds[0]))
    streamed = relocalize_frames(relocalizer, cached)
    assert again.localized and streamed.localized
    assert (streamed.inliers, streamed.n_correspondences) == (again.inliers, again.n_correspondences)
    assert np.allclose(streamed.T_map_camera, again.T_map_camera)
    dt, dr = pose_error(streamed.T_map_camera, truths[0])
    assert dt < 0.1 and dr < 0.5, (dt, dr)
    # Without the cache the blank frames match nothing: the answer changes.
    blank = [cached[0]] + [replace(f, matched=None) for f in cached[1:]]
    assert relocalize_frames(relocalizer, blank).n_correspondences < streamed.n_correspondences


def test_multiframe_query_input_is_checked(street_db):
    frames, _ = _drive(street_db, [[1.5, 0.3, 1.6], [0.5, 0.3, 1.6]])
    relocalizer = Relocalizer(street_db, OpenCVBackend("sift"))
    with pytest.raises(LidarRelocError, match="at least one frame"):
        relocalize_frames(relocalizer, [])
    with pytest.raises(LidarRelocError, match="identity"):
        relocalize_frames(relocalizer, frames[1:])
    bad = replace(frames[1], T_ref_camera=np.full((4, 4), np.nan))
    with pytest.raises(LidarRelocError, match="finite 4x4"):
        relocalize_frames(relocalizer, [frames[0], bad])
