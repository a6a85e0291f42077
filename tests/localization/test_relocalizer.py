"""Relocalizer end to end: map database -> preprocessing -> retrieval -> fine stage -> PnP.

(1) Where the method's assumptions hold exactly: a map database built from a textured street, queried with
a perspective render of that same map at a known pose (the camera sees the map's intensity image).
(2) A smoke test on two kitti-odom04 frames (skipped without ../shared/data): the result is well-formed.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from pose_scenes import street_database

from app.config import LocalizationConfig, MapBuildConfig, MapDatabaseConfig
from app.errors import CameraError, ImageError, MapDatabaseError
from app.features.classical import OpenCVBackend
from app.geometry import make_pose, pose_error
from app.io.types import PinholeCamera
from app.localization.pipeline import Relocalizer, pose_within_prior
from app.localization.views import level_camera_pose
from app.mapdb import build_map_database
from app.types import PosePrior, Reason, Status

CAMERA = PinholeCamera(800, 300, 450.0, 450.0, 399.5, 149.5)
KITTI = Path(__file__).resolve().parents[3] / "shared" / "data" / "kitti-odom04"


@pytest.fixture(scope="module")
def street_db(tmp_path_factory):
    return street_database(tmp_path_factory.mktemp("db") / "street")


@pytest.fixture(scope="module")
def relocalizer(street_db):
    return Relocalizer(street_db, OpenCVBackend("sift"))


def render_query(db, position, heading) -> tuple[np.ndarray, np.ndarray]:
    T_true = level_camera_pose(make_pose(np.eye(3), position), np.asarray(heading, np.float64))
    return db.projector().render_perspective(T_true, CAMERA).image, T_true


QUERIES = [
    ([1.0, 0.5, 1.6], (1.0, 0.1, 0.0)),
    ([-2.7, -1.0, 1.5], (-1.0, 0.3, 0.0)),
    ([3.2, 1.2, 1.7], (1.0, -0.6, 0.0)),
]


@pytest.mark.parametrize("position, heading", QUERIES, ids=["forward", "backward", "oblique"])
def test_render_of_the_map_is_relocalized_within_10cm_half_degree(street_db, relocalizer, position, heading):
    image, T_true = render_query(street_db, position, heading)
    result = relocalizer.relocalize(image, CAMERA)
    assert result.status is Status.localized, result.reason
    dt, dr = pose_error(result.T_map_camera, T_true)
    assert dt < 0.1 and dr < 0.5, (dt, dr)
    assert result.inliers >= LocalizationConfig().min_inliers and 0 < result.inlier_ratio <= 1
    assert 1 <= len(result.candidates) <= 3
    assert {"preprocess", "retrieval", "matching", "lifting", "pnp", "total"} <= set(result.timings_ms)
    assert result.timings_ms["total"] >= result.timings_ms["matching"]


def test_upsampled_stage_one_keeps_the_coordinates_right(street_db):
    """Stage 1 at twice the working resolution (query and window alike): other keypoints, same frames, so
    the pose is as good; a wrong coordinate mapping would show up as a failure or a large error."""
    image, T_true = render_query(street_db, *QUERIES[2])
    trace_counts = []
    for upsample in (1.0, 2.0):
        relocalizer = Relocalizer(
            street_db, OpenCVBackend("sift"), LocalizationConfig(stage1_upsample=upsample)
        )
        result, _, trace = relocalizer.relocalize_detailed(image, CAMERA)
        assert result.localized, (upsample, result.reason)
        dt, dr = pose_error(result.T_map_camera, T_true)
        assert dt < 0.1 and dr < 0.5, (upsample, dt, dr)
        trace_counts.append(sum(int((t.matches.stage == 1).sum()) for t in trace.rounds[0]))
    assert trace_counts[1] != trace_counts[0]  # stage 1 did run on other (larger) images


def test_cached_window_features_give_the_answers_of_a_fresh_extraction(street_db):
    """A query that asks for windows an earlier query matched reuses their stage-1 features: the same
    candidates, correspondences and pose as a relocalizer that extracts every window every time."""
    fresh = Relocalizer(street_db, OpenCVBackend("sift"), LocalizationConfig(map_feature_cache=0))
    cached = Relocalizer(street_db, OpenCVBackend("sift"), LocalizationConfig(map_feature_cache=4))
    assert fresh.map_features is None and cached.map_features is not None
    lookups = []
    for position, heading in [QUERIES[0], QUERIES[0], QUERIES[1], QUERIES[2], QUERIES[0]]:
        image, _ = render_query(street_db, position, heading)
        hits, misses = cached.map_features.hits, cached.map_features.misses
        expected = fresh.relocalize(image, CAMERA)
        result, _, trace = cached.relocalize_detailed(image, CAMERA)
        assert result.status is expected.status is Status.localized, result.reason
        assert (result.inliers, result.n_correspondences) == (expected.inliers, expected.n_correspondences)
        assert [c.panorama_id for c in result.candidates] == [c.panorama_id for c in expected.candidates]
        np.testing.assert_array_equal(result.T_map_camera, expected.T_map_camera)
        # every matched view asks the cache once
        lookups.append((cached.map_features.hits - hits, cached.map_features.misses - misses))
        assert sum(lookups[-1]) == len(trace.rounds[0]) > 0
    assert lookups[0][0] == 0 and lookups[1] == (sum(lookups[0]), 0)  # the same query again: all cached
    assert len(cached.map_features) <= 4


def test_a_prior_that_excludes_the_map_gives_no_candidate(street_db, relocalizer):
    image, _ = render_query(street_db, *QUERIES[0])
    prior = PosePrior(position=np.array([500.0, 0.0, 0.0]), radius_m=10.0)
    result = relocalizer.relocalize(image, CAMERA, prior=prior)
    assert result.status is Status.not_localized and result.reason is Reason.no_candidate
    assert result.T_map_camera is None and result.candidates == []


def test_pose_within_prior_bounds_position_and_heading():
    up = np.array([0.0, 0.0, 1.0])
    # Optical axis along +y: heading 90 deg counter-clockwise from +x.
    T = level_camera_pose(make_pose(np.eye(3), [3.0, 4.0, 0.0]), np.array([0.0, 1.0, 0.0]))
    assert pose_within_prior(T, PosePrior(np.zeros(3), radius_m=5.0), up)  # exactly 5 m away
    assert not pose_within_prior(T, PosePrior(np.zeros(3), radius_m=4.9), up)
    assert pose_within_prior(T, PosePrior(np.zeros(3), radius_m=4.9), up, margin_m=0.2)
    facing = PosePrior(np.zeros(3), radius_m=10.0, heading_deg=100.0, heading_tolerance_deg=15.0)
    assert pose_within_prior(T, facing, up)
    assert not pose_within_prior(T, replace(facing, heading_deg=-90.0), up)  # the other way down the street
    assert not pose_within_prior(T, replace(facing, heading_tolerance_deg=5.0), up)
    assert pose_within_prior(T, replace(facing, heading_tolerance_deg=5.0), up, margin_deg=6.0)
    # Headings wrap around: 90 deg is 20 deg from -250 deg.
    assert pose_within_prior(T, replace(facing, heading_deg=-250.0, heading_tolerance_deg=21.0), up)


def test_a_pose_outside_the_prior_is_withdrawn(street_db, relocalizer):
    """The prior's region holds the panoramas at x = -3 and 0 (so retrieval has candidates) but not the
    camera at x = 1, 7 m from its centre: without a margin the fine stage's true pose contradicts the prior
    and is not returned; a region 1 m wider holds the camera and the same pose is returned. The default
    margin (1 m beyond the radius) keeps it too: a right pose may lie that far beyond a region's edge."""
    image, T_true = render_query(street_db, *QUERIES[0])
    narrow = PosePrior(position=np.array([-6.0, 0.5, 1.6]), radius_m=6.5)
    distance = np.linalg.norm(T_true[:3, 3] - narrow.position)
    assert narrow.radius_m < distance < narrow.radius_m + LocalizationConfig().prior_margin_m
    strict = Relocalizer(street_db, OpenCVBackend("sift"), LocalizationConfig(prior_margin_m=0.0))
    result = strict.relocalize(image, CAMERA, prior=narrow)
    assert result.status is Status.not_localized and result.reason is Reason.outside_prior
    assert result.T_map_camera is None and result.candidates and result.inliers >= 50
    wide = replace(narrow, radius_m=7.5)
    result = strict.relocalize(image, CAMERA, prior=wide)
    assert result.localized, result.reason
    assert pose_error(result.T_map_camera, T_true)[0] < 0.1
    result = relocalizer.relocalize(image, CAMERA, prior=narrow)
    assert result.localized, result.reason
    assert pose_error(result.T_map_camera, T_true)[0] < 0.1
    unchecked = Relocalizer(street_db, OpenCVBackend("sift"), LocalizationConfig(prior_margin_m=None))
    assert unchecked.relocalize(image, CAMERA, prior=narrow).localized


def test_pure_noise_is_not_localized(relocalizer):
    noise = np.random.default_rng(0).integers(0, 256, (CAMERA.height, CAMERA.width, 3), dtype=np.uint8)
    result = relocalizer.relocalize(noise, CAMERA)
    assert result.status is Status.not_localized and result.T_map_camera is None
    assert result.reason in (Reason.too_few_matches, Reason.too_few_inliers)
    assert len(result.candidates) > 0  # retrieval always ranks something; the fine stage refused it


def test_concurrent_calls_give_the_sequential_results(street_db, relocalizer):
    images = [render_query(street_db, p, h)[0] for p, h in QUERIES[:2]]
    sequential = [relocalizer.relocalize(image, CAMERA) for image in images]
    with ThreadPoolExecutor(max_workers=3) as pool:
        concurrent = list(pool.map(lambda image: relocalizer.relocalize(image, CAMERA), images * 2))
    for k, result in enumerate(concurrent):
        expected = sequential[k % len(images)]
        assert result.status is expected.status and result.inliers == expected.inliers
        assert np.allclose(result.T_map_camera, expected.T_map_camera)


def test_bad_input_raises_typed_errors(street_db, relocalizer):
    image, _ = render_query(street_db, *QUERIES[0])
    with pytest.raises(CameraError):
        relocalizer.relocalize(image, replace(CAMERA, width=640))
    with pytest.raises(ImageError):
        relocalizer.relocalize(image.astype(np.float32), CAMERA)
    with pytest.raises(MapDatabaseError, match="sift"):
        Relocalizer(street_db, OpenCVBackend("orb"))


@pytest.mark.skipif(not KITTI.is_dir(), reason=f"{KITTI} is absent (KITTI data is not in the repo)")
def test_kitti_two_frames_smoke(tmp_path):
    """Map from frames 0 and 2, query camera 2 of frame 1: any status, but a well-formed result."""
    import cv2

    from app.io.kitti import KittiSequence

    sequence = KittiSequence(KITTI)
    # Static filtering needs >= 3 scans per cell; with two scans it would remove everything.
    cloud, trajectory = sequence.build_map([0, 2], MapBuildConfig(static_min_scans=0))
    db = build_map_database(
        cloud,
        trajectory,
        tmp_path / "kitti",
        MapDatabaseConfig(backend="sift"),
        backend=OpenCVBackend("sift"),
    )
    camera = sequence.camera_intrinsics(2)
    image = cv2.imread(str(sequence.image_path(1, 2)), cv2.IMREAD_COLOR)
    result = Relocalizer(db, OpenCVBackend("sift")).relocalize(image, camera)
    assert result.status in (Status.localized, Status.not_localized)
    if result.localized:
        assert result.reason is None and result.T_map_camera.shape == (4, 4)
        assert np.allclose(result.T_map_camera[:3, :3] @ result.T_map_camera[:3, :3].T, np.eye(3), atol=1e-6)
        assert result.inliers >= LocalizationConfig().min_inliers
    else:
        assert isinstance(result.reason, Reason) and result.T_map_camera is None
    assert result.timings_ms["total"] > 0 and all(v >= 0 for v in result.timings_ms.values())
    assert all(0 <= c.panorama_id < db.n_panoramas for c in result.candidates)


def test_distorted_camera_is_relocalized(street_db, relocalizer):
    """A query rendered through OpenCV distortion (barrel, k1 = -0.25): the pipeline undistorts its
    keypoints for PnP, so the pose is as accurate as with a pinhole camera."""
    distorted = replace(CAMERA, distortion=(-0.25, 0.05, 0.0, 0.0, 0.0))
    T_true = level_camera_pose(make_pose(np.eye(3), QUERIES[0][0]), np.asarray(QUERIES[0][1], np.float64))
    image = street_db.projector().render_perspective(T_true, distorted).image
    result = relocalizer.relocalize(image, distorted)
    assert result.localized, result.reason
    dt, dr = pose_error(result.T_map_camera, T_true)
    assert dt < 0.1 and dr < 0.5, (dt, dr)
    # Read as a pinhole camera, the same image gives a clearly worse pose (measured: ~1 m / 2 deg).
    ignored = relocalizer.relocalize(image, CAMERA)
    assert not ignored.localized or pose_error(ignored.T_map_camera, T_true)[0] > max(5 * dt, 0.2)


def perturbed_guess(T_true: np.ndarray, offset_m, yaw_deg: float) -> np.ndarray:
    """T_true moved by offset_m (map frame) and turned by yaw_deg about the map's up (z) axis."""
    from scipy.spatial.transform import Rotation

    guess = T_true.copy()
    guess[:3, :3] = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix() @ T_true[:3, :3]
    guess[:3, 3] += np.asarray(offset_m, np.float64)
    return guess


def test_a_pose_guess_tracks_without_retrieval(street_db, relocalizer):
    """A prior with a guess 0.8 m and 6 deg off the truth: no retrieval runs; the fine stage matches the two
    panoramas nearest the guess, at the windows facing its heading, and finds the true pose."""
    image, T_true = render_query(street_db, *QUERIES[0])  # x = 1, looking along +x
    guess = perturbed_guess(T_true, [-0.8, 0.0, 0.0], 6.0)
    result = relocalizer.relocalize(image, CAMERA, PosePrior(guess[:3, 3], 3.0, None, 15.0, pose=guess))
    assert result.localized and result.mode == "tracking", result.reason
    dt, dr = pose_error(result.T_map_camera, T_true)
    assert dt < 0.1 and dr < 0.5, (dt, dr)
    assert "retrieval" not in result.timings_ms and "tracking_views" in result.timings_ms
    positions = street_db.panorama_poses[:, :3, 3]
    nearest = np.argsort(np.linalg.norm(positions - guess[:3, 3], axis=1))[:2]
    assert [c.panorama_id for c in result.candidates] == nearest.tolist()  # x = 0, then x = -3
    global_result = relocalizer.relocalize(image, CAMERA)
    assert global_result.mode == "global" and "retrieval" in global_result.timings_ms


def test_a_lost_track_is_not_localized_with_its_reason(street_db, relocalizer):
    """A guess facing the wrong way down the street matches the windows behind the camera: not localized
    (never a pose from the wrong view); a guess where the map has no panorama: no_candidate."""
    image, T_true = render_query(street_db, *QUERIES[0])
    backwards = perturbed_guess(T_true, [0.0, 0.0, 0.0], 180.0)
    result = relocalizer.relocalize(
        image, CAMERA, PosePrior(backwards[:3, 3], 3.0, None, 15.0, pose=backwards)
    )
    assert result.mode == "tracking" and not result.localized and result.T_map_camera is None
    assert result.reason in (
        Reason.too_few_matches,
        Reason.too_few_inliers,
        Reason.pnp_failed,
        Reason.outside_prior,
    )
    away = perturbed_guess(T_true, [60.0, 0.0, 0.0], 0.0)
    result = relocalizer.relocalize(image, CAMERA, PosePrior(away[:3, 3], 3.0, None, 15.0, pose=away))
    assert result.reason is Reason.no_candidate and result.candidates == []


def test_a_guess_that_is_not_a_rigid_transform_is_refused(street_db, relocalizer):
    from app.errors import LidarRelocError

    image, T_true = render_query(street_db, *QUERIES[0])
    for bad in (T_true * 2.0, T_true[:3], np.full((4, 4), np.nan)):
        with pytest.raises(LidarRelocError, match="prior.pose"):
            relocalizer.relocalize(image, CAMERA, PosePrior(np.zeros(3), 3.0, pose=bad))


def test_early_exit_stops_matching_once_the_pose_is_certain(street_db):
    """A render gives hundreds of inliers on its first candidate: with early_exit_inliers the fine stage
    matches that candidate only, and the pose is as accurate as with every candidate matched."""
    image, T_true = render_query(street_db, *QUERIES[0])
    views = {}
    for threshold in (None, 60):
        relocalizer = Relocalizer(
            street_db, OpenCVBackend("sift"), LocalizationConfig(early_exit_inliers=threshold)
        )
        result, retrieval, trace = relocalizer.relocalize_detailed(image, CAMERA)
        assert result.localized, (threshold, result.reason)
        assert pose_error(result.T_map_camera, T_true)[0] < 0.1
        views[threshold] = len(trace.rounds[0])
    assert views[None] == len(retrieval.selected) >= 2 and views[60] == 1
