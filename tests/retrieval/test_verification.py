"""Geometric verification of retrieval candidates against known poses and known projections."""

from dataclasses import dataclass, field

import numpy as np
import pytest
from retrieval_doubles import FixedFeatures

from app.config import RetrievalConfig
from app.features.base import Features
from app.geometry import make_pose
from app.io.types import PinholeCamera
from app.retrieval.index import MapKeypoints
from app.retrieval.query import QueryImage
from app.retrieval.retriever import Retriever
from app.retrieval.verification import promote_verified, verify_candidate

CAMERA = PinholeCamera(64, 48, 32.0, 32.0, 31.5, 23.5)
# Camera looking along the map's +x (x right = map -y, y down = map -z), at x = 10 m.
R_MAP_CAMERA = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
T_MAP_CAMERA = make_pose(R_MAP_CAMERA, np.array([10.0, 0.0, 0.0]))


def seen_points(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(pixels (n, 2), map points (n, 3)) of points 5-20 m in front of T_MAP_CAMERA, below the horizon row."""
    pixels = np.column_stack([rng.uniform(2, 62, n), rng.uniform(20, 46, n)])
    depth = rng.uniform(5, 20, n)
    in_camera = np.column_stack(
        [
            (pixels[:, 0] - CAMERA.cx) / CAMERA.fx * depth,
            (pixels[:, 1] - CAMERA.cy) / CAMERA.fy * depth,
            depth,
        ]
    )
    return pixels, in_camera @ R_MAP_CAMERA.T + T_MAP_CAMERA[:3, 3]


def unit(rng: np.random.Generator, n: int, dim: int = 32) -> np.ndarray:
    d = rng.normal(size=(n, dim))
    return (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)


def test_verification_recovers_the_pose_of_matching_map_points():
    rng = np.random.default_rng(1)
    pixels, points = seen_points(rng, 60)
    descriptors = unit(rng, 60)
    found = verify_candidate(pixels, descriptors, descriptors, points, CAMERA)
    assert found.matches == 60 and found.inliers >= 58
    np.testing.assert_allclose(found.T_map_camera[:3, 3], T_MAP_CAMERA[:3, 3], atol=1e-3)
    np.testing.assert_allclose(found.T_map_camera[:3, :3], R_MAP_CAMERA, atol=1e-4)


def test_the_same_descriptors_on_the_wrong_points_find_no_consensus():
    rng = np.random.default_rng(2)
    pixels, points = seen_points(rng, 60)
    descriptors = unit(rng, 60)
    shuffled = points[rng.permutation(60)]
    found = verify_candidate(pixels, descriptors, descriptors, shuffled, CAMERA)
    assert found.matches == 60 and found.inliers < 15


def test_keypoints_without_a_map_point_do_not_match():
    rng = np.random.default_rng(3)
    pixels, points = seen_points(rng, 30)
    descriptors = unit(rng, 30)
    points[:27] = np.nan
    found = verify_candidate(pixels, descriptors, descriptors, points, CAMERA)
    assert found.matches == 3 and found.inliers == 0 and found.T_map_camera is None


N_PANORAMAS, PER_PANORAMA, TRUE_PANORAMA, LOOK_ALIKE = 8, 100, 5, 2


@dataclass
class GeometricMap:
    """Stands in for a MapDatabase: keypoints with descriptors and map points per panorama."""

    keypoints: MapKeypoints
    points: np.ndarray  # (N_PANORAMAS * PER_PANORAMA, 3)
    panorama_poses: np.ndarray
    retrieval_config: RetrievalConfig
    face_px: int = 64
    hec: bool = True
    elevation_coverage: tuple = field(
        default_factory=lambda: (np.arange(-90.0, 91.0), np.where(np.arange(-90.0, 90.0) < 10, 1.0, 0.0))
    )

    def map_keypoints(self):
        return self.keypoints

    def stored_window_index(self):
        return None

    def panorama_keypoint_points(self, k: int, rows: np.ndarray | None = None) -> np.ndarray:
        points = self.points[k * PER_PANORAMA : (k + 1) * PER_PANORAMA]
        return points if rows is None else points[rows]


@pytest.fixture(scope="module")
def look_alike_scene():
    """Panorama 2 holds the query's own descriptors on the wrong points (a look-alike facade); panorama
    5 holds them with noise on the points the query sees."""
    rng = np.random.default_rng(7)
    n_seen = 60
    pixels, points = seen_points(rng, n_seen)
    query_descriptors = unit(rng, n_seen)
    descriptors = unit(rng, N_PANORAMAS * PER_PANORAMA)
    map_points = rng.uniform(-30, 30, (N_PANORAMAS * PER_PANORAMA, 3))
    columns = rng.uniform(0, 256, N_PANORAMAS * PER_PANORAMA)
    elevations = rng.uniform(-8, 8, N_PANORAMAS * PER_PANORAMA)
    for k, noise in ((TRUE_PANORAMA, 0.15), (LOOK_ALIKE, 0.0)):
        rows = slice(k * PER_PANORAMA, k * PER_PANORAMA + n_seen)
        noisy = query_descriptors + noise * rng.normal(size=query_descriptors.shape)
        descriptors[rows] = noisy / np.linalg.norm(noisy, axis=1, keepdims=True)
        columns[rows] = rng.uniform(100, 160, n_seen)
        map_points[rows] = points if k == TRUE_PANORAMA else points[rng.permutation(n_seen)]
    offsets = np.arange(N_PANORAMAS + 1) * PER_PANORAMA
    poses = np.tile(np.eye(4), (N_PANORAMAS, 1, 1))
    poses[:, 0, 3] = 10.0 * np.arange(N_PANORAMAS)  # 10 m apart: no covisibility cluster joins them
    source = GeometricMap(
        MapKeypoints(columns, elevations, descriptors, offsets), map_points, poses, RetrievalConfig()
    )
    features = Features(pixels.astype(np.float32), np.ones(n_seen, np.float32), query_descriptors)
    query = QueryImage(np.zeros((48, 64), np.uint8), CAMERA, 1.0, CAMERA, np.zeros((48, 64), np.uint8))
    return source, query, features


def retriever_config(verify: int) -> RetrievalConfig:
    return RetrievalConfig(
        vocabulary_size=16,
        kmeans_iterations=10,
        top_k=8,
        top_k_prime=1,
        heading_vote=False,
        verify_candidates=verify,
        verify_azimuth_margin_deg=180.0,
    )


def test_verification_ranks_the_geometrically_consistent_panorama_above_a_look_alike(look_alike_scene):
    source, query, features = look_alike_scene
    by_descriptor = Retriever(source, FixedFeatures(features), retriever_config(0)).retrieve(query)
    assert by_descriptor.ranked[0].panorama_id == LOOK_ALIKE
    verified = Retriever(source, FixedFeatures(features), retriever_config(8)).retrieve(query)
    assert verified.ranked[0].panorama_id == TRUE_PANORAMA
    assert verified.ranked[0].score == pytest.approx(1.0)
    # The others keep their descriptor order below it (chance-level inliers promote nothing else).
    assert all(c.score < 1.0 for c in verified.ranked[1:])
    others = [c.panorama_id for c in by_descriptor.ranked if c.panorama_id != TRUE_PANORAMA]
    assert [c.panorama_id for c in verified.ranked[1:]] == others
    assert [c.panorama_id for c in verified.selected] == [TRUE_PANORAMA]
    assert "retrieval_verify" in verified.timings_ms


def test_only_inliers_above_the_querys_own_noise_are_promoted():
    hits = [(10, 0, 0.9), (11, 1, 0.8), (12, 2, 0.7), (13, 3, 0.6), (14, 4, 0.5), (15, 5, 0.4)]
    # Five verified: chance-level 9-12 inliers, and one (13) well above them; 15 is not verified.
    promoted = promote_verified(hits, [10, 12, 9, 40, 11], noise_sigmas=2.0)
    assert [p for p, _, _ in promoted] == [13, 10, 11, 12, 14, 15]
    assert promoted[0][2] == 1.0 and promoted[0][1] == 3  # keeps its window
    scores = [s for _, _, s in promoted]
    assert scores == sorted(scores, reverse=True)
    np.testing.assert_allclose(np.array(scores[1:]) / scores[1], np.array([0.9, 0.8, 0.7, 0.5, 0.4]) / 0.9)


def test_chance_level_inliers_leave_the_order_alone():
    hits = [(1, 0, 0.9), (2, 0, 0.8), (3, 0, 0.7), (4, 0, 0.6)]
    assert promote_verified(hits, [11, 12, 10, 12], noise_sigmas=2.0) == hits  # floor 11.5 + 2 x sqrt(11.5)
    assert promote_verified(hits, [0, 0, 0, 0], noise_sigmas=2.0) == hits  # no pose anywhere
    assert promote_verified(hits, [], noise_sigmas=2.0) == hits
