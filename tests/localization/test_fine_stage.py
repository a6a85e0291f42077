"""The fine stage against a map whose intensity image is what the camera sees (known poses).

A textured street is projected into a HEC panorama with MapProjector; the query is a perspective render of
the same map at a known pose (the method's assumption holding exactly). fine_localize must recover that
pose through the panorama window (also across the panorama's wrap-around).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pytest
from pose_scenes import street_cloud
from scipy.spatial.transform import Rotation

from app.config import LocalizationConfig, RetrievalConfig
from app.features.base import Features
from app.features.classical import OpenCVBackend
from app.geometry import make_pose, pose_error
from app.io.types import PinholeCamera
from app.localization.matching import MatchImage
from app.localization.pipeline import FineTrace, consistent_with_views, fine_localize, views_up
from app.localization.views import (
    PanoramaWindowView,
    features_in_window,
    level_camera_pose,
    view_consistency,
)
from app.projection.hec import panorama_pixels_to_directions
from app.projection.panorama import MapProjector
from app.retrieval.query import preprocess_query
from app.retrieval.windows import crop_window, geometry_for_camera
from app.types import Candidate, Reason

CAMERA = PinholeCamera(800, 300, 450.0, 450.0, 399.5, 149.5)
FACE_PX = 480


@dataclass
class StreetMap:
    """The street's points and its one panorama, as the fine stage reads them from a map database."""

    projector: MapProjector
    panorama_pose: np.ndarray
    image: np.ndarray
    index: np.ndarray
    points_xyz: np.ndarray
    covisibility: np.ndarray
    n_panoramas: int = 4
    face_px: int = FACE_PX
    hec: bool = True
    stored: Features | None = None  # the four faces' features in panorama pixels, as a database stores them

    @property
    def panorama_poses(self) -> np.ndarray:
        return self.panorama_pose[None]

    def panorama_image(self, k: int) -> np.ndarray:  # noqa: ARG002 (MapView protocol)
        return self.image

    def panorama_point_index(self, k: int) -> np.ndarray:  # noqa: ARG002 (MapView protocol)
        return self.index

    def panorama_window(self, k: int, x0: int, width: int) -> tuple[np.ndarray, np.ndarray]:  # noqa: ARG002
        return crop_window(self.image, x0, width), crop_window(self.index, x0, width)

    def panorama_features(self, k: int) -> tuple[Features, np.ndarray]:  # noqa: ARG002 (MapView protocol)
        return self.stored, np.zeros(len(self.stored), np.int64)


@pytest.fixture(scope="module")
def street() -> StreetMap:
    cloud = street_cloud()
    projector = MapProjector(cloud)
    pose = make_pose(np.eye(3), [0.0, 0.0, 1.7])
    panorama = projector.project_panorama(pose)
    return StreetMap(
        projector, pose, panorama.image, panorama.point_index, cloud.xyz, np.full(len(cloud), 10, np.int32)
    )


def query_at(street: StreetMap, position, heading):
    """A render of the map at a known pose, preprocessed as a query, and the window facing it."""
    T_true = level_camera_pose(make_pose(np.eye(3), position), np.asarray(heading, np.float64))
    image = street.projector.render_perspective(T_true, CAMERA).image
    query = preprocess_query(image, CAMERA, face_px=FACE_PX)
    geometry = geometry_for_camera(query.camera_scaled, FACE_PX, True, RetrievalConfig())
    centres = geometry.centre_columns()
    directions = panorama_pixels_to_directions(centres, np.full(len(centres), FACE_PX / 2 - 0.5), FACE_PX)
    window = int(np.argmax(directions @ (street.panorama_pose[:3, :3].T @ T_true[:3, 2])))
    candidate = Candidate(panorama_id=0, score=1.0, position=street.panorama_pose[:3, 3], window=window)
    return T_true, query, geometry, candidate


def run(street, query, view, candidates, config=None, trace=None):
    return fine_localize(
        MatchImage(query.original_gray, query.gray),
        CAMERA,
        candidates,
        view,
        street,
        OpenCVBackend("sift"),
        config or LocalizationConfig(),
        trace=trace,
    )


@pytest.mark.parametrize("heading", [(1.0, 0.2, 0.0), (1.0, 1.0, 0.0)], ids=["front", "across-the-seam"])
def test_panorama_window_recovers_the_render_pose(street, heading):
    T_true, query, geometry, candidate = query_at(street, [1.0, 0.5, 1.6], heading)
    x0, width = geometry.columns(candidate.window)
    if heading[1] == heading[0]:  # 45 deg left of the front face's centre: the window wraps around
        assert x0 + width > 4 * FACE_PX
    timings = {}
    result = fine_localize(
        MatchImage(query.original_gray, query.gray),
        CAMERA,
        [candidate],
        PanoramaWindowView(street, geometry.columns),
        street,
        OpenCVBackend("sift"),
        LocalizationConfig(),
        timings=timings,
    )
    assert result.localized, result.reason
    dt, dr = pose_error(result.T_map_camera, T_true)
    assert dt < 0.1 and dr < 0.5, (dt, dr)
    assert result.inliers >= 100 and result.inlier_ratio > 0.5
    assert result.covariance.shape == (6, 6) and np.all(np.linalg.eigvalsh(result.covariance) > 0)
    assert {"views", "matching", "lifting", "pnp"} <= set(timings)


def test_the_level_consensus_option_recovers_the_render_pose(street):
    """With upright_threshold_deg set, PnP solves on what a level camera about the matched views' up
    explains; the query (a level render) is found as without it. A threshold that no real match meets
    (0.001 deg) leaves nothing to solve: the option reaches PnP through the fine stage."""
    T_true, query, geometry, candidate = query_at(street, [1.0, 0.5, 1.6], (1.0, 0.2, 0.0))
    view = PanoramaWindowView(street, geometry.columns)
    result = run(street, query, view, [candidate], LocalizationConfig(upright_threshold_deg=1.5))
    assert result.localized, result.reason
    dt, dr = pose_error(result.T_map_camera, T_true)
    assert dt < 0.1 and dr < 0.5, (dt, dr)
    assert result.inliers >= 100 and result.inlier_ratio > 0.5
    strict = run(street, query, view, [candidate], LocalizationConfig(upright_threshold_deg=0.001))
    assert not strict.localized


def test_the_views_up_is_their_panoramas_up():
    T_pano = make_pose(Rotation.from_rotvec([0.03, -0.02, 1.2]).as_matrix(), [4.0, -2.0, 1.0])
    viewpoints = [level_camera_pose(T_pano, np.array(d, np.float64)) for d in ([1, 0, 0], [0.3, 1, 0])]
    np.testing.assert_allclose(views_up(viewpoints), T_pano[:3, 2], atol=1e-12)
    assert views_up([]) is None


def test_covisibility_filter_drops_points_seen_from_few_panoramas(street):
    _, query, geometry, candidate = query_at(street, [1.0, 0.5, 1.6], (1.0, 0.2, 0.0))
    on_walls = np.abs(street.points_xyz[:, 1]) > 5.9
    low_walls = replace(street, covisibility=np.where(on_walls, 1, 10).astype(np.int32))
    trace = FineTrace()
    result = run(low_walls, query, PanoramaWindowView(low_walls, geometry.columns), [candidate], trace=trace)
    view_trace = trace.rounds[0][0]
    lifted = view_trace.point_ids >= 0
    assert on_walls[view_trace.point_ids[lifted]].mean() > 0.2  # the walls were matched...
    assert not on_walls[view_trace.point_ids[view_trace.kept]].any()  # ...and filtered out
    assert result.n_correspondences == len(np.unique(view_trace.point_ids[view_trace.kept]))
    unfiltered = run(
        low_walls,
        query,
        PanoramaWindowView(low_walls, geometry.columns),
        [candidate],
        LocalizationConfig(covisibility_filter=False),
    )
    assert unfiltered.n_correspondences > result.n_correspondences


def test_noise_image_is_not_localized(street):
    _, _, geometry, candidate = query_at(street, [1.0, 0.5, 1.6], (1.0, 0.2, 0.0))
    noise = np.random.default_rng(0).integers(0, 256, (CAMERA.height, CAMERA.width), dtype=np.uint8)
    noise_query = preprocess_query(noise, CAMERA, face_px=FACE_PX)
    view = PanoramaWindowView(street, geometry.columns)
    result = run(street, noise_query, view, [candidate])
    assert not result.localized and result.T_map_camera is None
    assert result.reason is Reason.too_few_matches
    assert result.candidates == [candidate]


def test_no_candidate(street):
    _, query, geometry, _ = query_at(street, [1.0, 0.5, 1.6], (1.0, 0.2, 0.0))
    result = run(street, query, PanoramaWindowView(street, geometry.columns), [])
    assert result.reason is Reason.no_candidate and result.T_map_camera is None


def test_thresholds_reject_a_weak_solution(street):
    """Inlier thresholds above what the query can reach give too_few_inliers, never a pose."""
    _, query, geometry, candidate = query_at(street, [1.0, 0.5, 1.6], (1.0, 0.2, 0.0))
    view = PanoramaWindowView(street, geometry.columns)
    result = run(street, query, view, [candidate], LocalizationConfig(min_inlier_ratio=0.999))
    assert result.reason is Reason.too_few_inliers and result.T_map_camera is None and result.inliers > 0


def test_stored_features_are_cut_to_the_window_and_its_rows():
    keypoints = np.array(
        [[5.0, 10.0], [1915.0, 200.0], [100.0, 300.0], [700.0, 200.0], [30.0, 479.0]], np.float32
    )
    features = Features(keypoints, np.arange(5, dtype=np.float32), np.eye(5, dtype=np.float32))
    window = features_in_window(features, x0=1900, y0=150, width=440, height=200, panorama_width=1920)
    # Window columns 1900..1919 then 0..419 (wraps), rows 150..349.
    assert window.scores.tolist() == [1.0, 2.0]
    assert np.allclose(window.keypoints, [[15.0, 50.0], [120.0, 150.0]])


def test_window_view_with_stored_features_localizes(street):
    T_true, query, geometry, candidate = query_at(street, [1.0, 0.5, 1.6], (1.0, 0.2, 0.0))
    backend = OpenCVBackend("sift")
    face_features = [
        backend.extract(np.ascontiguousarray(street.image[:, f * FACE_PX : (f + 1) * FACE_PX]), 1024)
        for f in range(4)
    ]
    stored = Features(
        np.vstack([f.keypoints + [k * FACE_PX, 0] for k, f in enumerate(face_features)]),
        np.concatenate([f.scores for f in face_features]),
        np.vstack([f.descriptors for f in face_features]),
    )
    street_with_features = replace(street, stored=stored)
    view = PanoramaWindowView(street_with_features, geometry.columns, (-30.0, 30.0), stored_features=True)
    image = view.for_candidate(candidate)
    assert image.features is not None and 0 < len(image.features) < len(stored)
    assert image.image.shape[0] < FACE_PX  # rows cut to the elevation band
    result = run(street_with_features, query, view, [candidate])
    assert result.localized, result.reason
    dt, dr = pose_error(result.T_map_camera, T_true)
    assert dt < 0.1 and dr < 0.5, (dt, dr)


def test_pose_consistency_with_the_matched_views():
    viewpoint = level_camera_pose(make_pose(np.eye(3), [0.0, 0.0, 1.7]), np.array([1.0, 0.0, 0.0]))
    config = LocalizationConfig()
    near = level_camera_pose(make_pose(np.eye(3), [6.0, 2.0, 1.5]), np.array([1.0, 0.5, 0.0]))
    assert consistent_with_views(near, [viewpoint], config)
    distance, heading, tilt = view_consistency(near, viewpoint)
    assert distance == pytest.approx(np.sqrt(36 + 4 + 0.04)) and heading == pytest.approx(
        np.degrees(np.arctan(0.5))
    )
    assert tilt == pytest.approx(0.0, abs=1e-9)
    far = level_camera_pose(make_pose(np.eye(3), [30.0, 0.0, 1.7]), np.array([1.0, 0.0, 0.0]))
    backwards = level_camera_pose(make_pose(np.eye(3), [1.0, 0.0, 1.7]), np.array([-1.0, 0.1, 0.0]))
    rolled = near @ make_pose(Rotation.from_euler("z", 45, degrees=True).as_matrix(), np.zeros(3))
    for pose in (far, backwards, rolled):
        assert not consistent_with_views(pose, [viewpoint], config)
    # The tilt bound (5 deg): 4 deg of pitch or roll pass, 6 deg do not, whatever the axis.
    for axis in ("x", "z"):
        for degrees, consistent in ((4.0, True), (6.0, False)):
            turned = near @ make_pose(
                Rotation.from_euler(axis, degrees, degrees=True).as_matrix(), np.zeros(3)
            )
            assert view_consistency(turned, viewpoint)[2] == pytest.approx(degrees, abs=1e-6)
            assert consistent_with_views(turned, [viewpoint], config) is consistent
    # Any one consistent view is enough; a bound of None is no bound; no viewpoints, no check.
    assert consistent_with_views(far, [viewpoint, far], config)
    assert consistent_with_views(far, [viewpoint], replace(config, max_view_distance_m=None))
    assert consistent_with_views(backwards, [], config)


def _trace(query_xy: np.ndarray, positions: np.ndarray, first_id: int):
    from app.localization.matching import Matches
    from app.localization.pipeline import ViewTrace

    n = len(query_xy)
    matches = Matches(query_xy, np.zeros((n, 2)), np.ones(n, np.float32), np.ones(n, np.int8))
    return ViewTrace(None, None, matches, np.arange(first_id, first_id + n), np.ones(n, bool), positions)


def test_a_look_alike_place_seen_by_more_views_is_flagged_by_the_one_right_view():
    """Three views: one of the right place (120 correspondences), two of a copy of it 15 m away (80 each).
    One PnP over all of them follows the copy; solved view by view, the right view beats each copy view."""
    from pose_scenes import make_scene

    from app.localization.pipeline import gather, view_rivalry
    from app.localization.pnp import estimate_pose

    scene = make_scene(n=300, noise_px=0.5, seed=4)
    config = LocalizationConfig()
    shift = np.array([15.0, 0.0, 0.0])
    right = _trace(scene.points_2d[:120], scene.points_3d[:120], 0)
    copies = [
        _trace(scene.points_2d[k : k + 80], scene.points_3d[k : k + 80] + shift, 1000 * k) for k in (120, 200)
    ]
    everything = gather([right, *copies])
    joint = estimate_pose(everything.query_xy, everything.positions, scene.camera, config)
    assert joint.success
    assert (
        np.linalg.norm(joint.T_map_camera[:3, 3] - (scene.T_map_camera[:3, 3] + shift)) < 0.05
    )  # the copy won
    rivalry = view_rivalry([right, *copies], joint.T_map_camera, scene.camera, config)
    assert rivalry.supporting_inliers >= 75 and rivalry.rival_inliers >= 115
    assert abs(rivalry.rival_distance_m - 15.0) < 0.05
    assert rivalry.ambiguous(config)
    # The right view seen with fewer correspondences than each copy view: the copy stands (no ambiguity).
    weak = _trace(scene.points_2d[:60], scene.points_3d[:60], 0)
    assert not view_rivalry([weak, *copies], joint.T_map_camera, scene.camera, config).ambiguous(config)
    # All views agreeing: no rival at all.
    agreeing = [
        _trace(scene.points_2d[k : k + 80], scene.points_3d[k : k + 80], 1000 * k) for k in (0, 100, 200)
    ]
    truth = scene.T_map_camera
    rivalry = view_rivalry(agreeing, truth, scene.camera, config)
    assert rivalry.rival_inliers == 0 and rivalry.supporting_inliers >= 75
    assert not rivalry.ambiguous(config)
