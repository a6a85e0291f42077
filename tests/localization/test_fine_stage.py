"""The fine stage against a map whose intensity image is what the camera sees (known poses).

A textured street is projected into a HEC panorama with MapProjector; the query is a perspective render of
the same map at a known pose (the method's assumption holding exactly). fine_localize must recover that
pose through the panorama window (also across the panorama's wrap-around) and through render-to-query.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pytest
from pose_scenes import street_cloud

from app.config import LocalizationConfig, RetrievalConfig
from app.features.classical import OpenCVBackend
from app.geometry import make_pose, pose_error
from app.io.types import PinholeCamera
from app.localization.matching import MatchImage
from app.localization.pipeline import FineTrace, fine_localize
from app.localization.types import Candidate, Reason
from app.localization.views import PanoramaWindowView, PerspectiveRenderView, level_camera_pose
from app.projection.hec import panorama_pixels_to_directions
from app.projection.panorama import MapProjector
from app.retrieval.query import preprocess_query
from app.retrieval.windows import geometry_for_camera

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

    @property
    def panorama_poses(self) -> np.ndarray:
        return self.panorama_pose[None]

    def panorama_image(self, k: int) -> np.ndarray:
        return self.image

    def panorama_point_index(self, k: int) -> np.ndarray:
        return self.index


@pytest.fixture(scope="module")
def street() -> StreetMap:
    cloud = street_cloud()
    projector = MapProjector(cloud)
    pose = make_pose(np.eye(3), [0.0, 0.0, 1.7])
    panorama = projector.project_panorama(pose)
    return StreetMap(projector, pose, panorama.image, panorama.point_index, cloud.xyz,
                     np.full(len(cloud), 10, np.int32))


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
    return fine_localize(MatchImage(query.original_gray, query.gray), CAMERA, candidates, view, street,
                         OpenCVBackend("sift"), config or LocalizationConfig(), trace=trace)


@pytest.mark.parametrize("heading", [(1.0, 0.2, 0.0), (1.0, 1.0, 0.0)], ids=["front", "across-the-seam"])
def test_panorama_window_recovers_the_render_pose(street, heading):
    T_true, query, geometry, candidate = query_at(street, [1.0, 0.5, 1.6], heading)
    x0, width = geometry.columns(candidate.window)
    if heading[1] == heading[0]:  # 45 deg left of the front face's centre: the window wraps around
        assert x0 + width > 4 * FACE_PX
    timings = {}
    result = fine_localize(MatchImage(query.original_gray, query.gray), CAMERA, [candidate],
                           PanoramaWindowView(street, geometry.columns), street, OpenCVBackend("sift"),
                           LocalizationConfig(), timings=timings)
    assert result.localized, result.reason
    dt, dr = pose_error(result.T_map_camera, T_true)
    assert dt < 0.1 and dr < 0.5, (dt, dr)
    assert result.inliers >= 100 and result.inlier_ratio > 0.5
    assert result.covariance.shape == (6, 6) and np.all(np.linalg.eigvalsh(result.covariance) > 0)
    assert {"views", "matching", "lifting", "pnp"} <= set(timings)


def test_render_to_query_rounds_recover_the_pose(street):
    T_true, query, geometry, candidate = query_at(street, [1.5, -0.8, 1.6], (1.0, -0.15, 0.0))
    view = PerspectiveRenderView(street.projector, CAMERA, query.scale, street.panorama_pose[None],
                                 geometry.columns, FACE_PX)
    trace = FineTrace()
    result = run(street, query, view, [candidate], LocalizationConfig(map_view="render", render_rounds=3), trace)
    assert result.localized, result.reason
    dt, dr = pose_error(result.T_map_camera, T_true)
    assert dt < 0.1 and dr < 0.5, (dt, dr)
    # The first render is from the panorama's origin (1.8 m away); later rounds render at the estimate.
    assert len(trace.rounds) >= 2 and len(trace.pnp) == len(trace.rounds)
    assert trace.rounds[1][0].view.label == "render at estimate"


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
    unfiltered = run(low_walls, query, PanoramaWindowView(low_walls, geometry.columns), [candidate],
                     LocalizationConfig(covisibility_filter=False))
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
