"""The Retriever on a tiny constructed map whose query sees one known window of one known panorama."""

from dataclasses import dataclass, field

import numpy as np
import pytest
from retrieval_doubles import FixedFeatures

from app.config import RetrievalConfig
from app.errors import MapDatabaseError
from app.features.base import Features
from app.io.types import PinholeCamera
from app.retrieval.descriptors import build_encoder
from app.retrieval.index import MapKeypoints, build_window_index
from app.retrieval.query import QueryImage
from app.retrieval.retriever import Retriever, covered_elevation_band, mutual_nn_count
from app.retrieval.windows import geometry_for_camera
from app.types import PosePrior

FACE = 64  # panorama 64 x 256; window stride 40 * 64 / 480 -> 5 px
N_PANORAMAS = 8
TRUE_PANORAMA = 5
TRUE_COLUMNS = (100.0, 160.0)
# The constructed query's keypoint positions are random, not a projection of the map: heading voting (tested
# in test_heading_vote.py) has no geometry to vote on here, so these tests check the descriptor ranking alone.
CONFIG = RetrievalConfig(
    vocabulary_size=16, kmeans_iterations=10, top_k=50, top_k_prime=3, cluster_eps_m=2.5, heading_vote=False
)
CAMERA = PinholeCamera(64, 48, 32.0, 32.0, 31.5, 23.5)  # 90 deg wide -> a 64-column window


@dataclass
class ConstructedMap:
    """Stands in for a MapDatabase: what the Retriever reads, built from known keypoints."""

    keypoints: MapKeypoints
    panorama_poses: np.ndarray
    retrieval_config: RetrievalConfig
    face_px: int = FACE
    hec: bool = True
    elevation_coverage: tuple = field(
        default_factory=lambda: (np.arange(-90.0, 91.0), np.where(np.arange(-90.0, 90.0) < 10, 1.0, 0.0))
    )
    stored: object = None

    def map_keypoints(self):
        return self.keypoints

    def stored_window_index(self):
        return self.stored


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(7)
    per_panorama = 300
    descriptors = rng.normal(size=(N_PANORAMAS * per_panorama, 32)).astype(np.float32)
    descriptors /= np.linalg.norm(descriptors, axis=1, keepdims=True)
    columns = rng.uniform(0, 4 * FACE, N_PANORAMAS * per_panorama)
    elevations = rng.uniform(-8, 8, N_PANORAMAS * per_panorama)
    offsets = np.arange(N_PANORAMAS + 1) * per_panorama
    keypoints = MapKeypoints(columns, elevations, descriptors, offsets)
    poses = np.tile(np.eye(4), (N_PANORAMAS, 1, 1))
    poses[:, 0, 3] = 2.0 * np.arange(N_PANORAMAS)
    # The query: panorama TRUE_PANORAMA's keypoints inside TRUE_COLUMNS, re-observed with noise, plus
    # clutter above the map's coverage (elevation > 10 deg: image rows near the top).
    span = slice(offsets[TRUE_PANORAMA], offsets[TRUE_PANORAMA + 1])
    inside = (columns[span] >= TRUE_COLUMNS[0]) & (columns[span] < TRUE_COLUMNS[1])
    seen = descriptors[span][inside] + 0.05 * rng.normal(size=(int(inside.sum()), 32))
    clutter = rng.normal(size=(40, 32))
    query_descriptors = np.concatenate([seen, clutter]).astype(np.float32)
    xy = np.column_stack(
        [rng.uniform(0, 63, len(query_descriptors)), np.r_[np.full(len(seen), 23.5), np.full(40, 2.0)]]
    ).astype(np.float32)
    features = Features(xy, np.ones(len(xy), np.float32), query_descriptors)
    query = QueryImage(np.zeros((48, 64), np.uint8), CAMERA, 1.0, CAMERA, np.zeros((48, 64), np.uint8))
    return ConstructedMap(keypoints, poses, CONFIG), query, features, int(inside.sum())


_RETRIEVERS: dict = {}


def retrieve(scene, config=CONFIG, **kwargs):
    """One Retriever per config for the module (its vocabulary and window index are built once)."""
    source, query, features, _ = scene
    if config not in _RETRIEVERS:
        _RETRIEVERS[config] = Retriever(source, FixedFeatures(features), config)
    return _RETRIEVERS[config].retrieve(query, **kwargs)


def test_best_panorama_and_window_are_the_ones_the_query_saw(scene):
    result = retrieve(scene)
    best = result.ranked[0]
    assert best.panorama_id == TRUE_PANORAMA
    x0, width = result.window_columns(best.window)
    assert width == FACE  # 90-degree camera on HEC faces
    assert abs(x0 - TRUE_COLUMNS[0]) <= 10  # the window that contains the seen columns
    assert len(result.ranked) == N_PANORAMAS  # K = 50 capped by the map size
    scores = [c.score for c in result.ranked]
    assert scores == sorted(scores, reverse=True) and scores[0] > 2 * scores[1]
    np.testing.assert_allclose(best.position, [2.0 * TRUE_PANORAMA, 0, 0])


def test_selection_keeps_top_k_prime_of_the_largest_cluster(scene):
    result = retrieve(scene)
    # Panoramas 2 m apart, eps 2.5 m, weights = similarity / best: only the best (5) and its neighbours
    # (4, 6: their neighbourhood holds the best's weight 1) are core points; 3 and 7 join as border points;
    # the others are noise whatever their similarity rank.
    cluster = [c.panorama_id for c in result.ranked if c.panorama_id in {3, 4, 5, 6, 7}]
    assert [c.panorama_id for c in result.selected] == cluster[:3]
    no_clustering = retrieve(
        scene, RetrievalConfig(**{**CONFIG.__dict__, "clustering": False}), top_k_prime=2
    )
    assert len(no_clustering.selected) == 2


def test_prior_restricts_candidates(scene):
    far = retrieve(scene, prior=PosePrior(position=np.zeros(3), radius_m=3.0))
    assert {c.panorama_id for c in far.ranked} == {0, 1}
    near = retrieve(scene, prior=PosePrior(position=np.array([9.0, 0, 0]), radius_m=1.5), top_k=1)
    assert [c.panorama_id for c in near.ranked] == [TRUE_PANORAMA]
    nothing = retrieve(scene, prior=PosePrior(position=np.array([500.0, 0, 0]), radius_m=1.0))
    assert nothing.ranked == [] and nothing.selected == []


def test_heading_prior_away_from_the_seen_direction_loses_the_true_window(scene):
    result = retrieve(scene)
    true_heading = retrieve(scene).geometry.centre_columns()[result.ranked[0].window]
    # Window centre column -> azimuth: HEC columns are equi-angular, column 31.5 is straight ahead (+x).
    heading = -(true_heading - 31.5) * 360.0 / (4 * FACE)
    towards = retrieve(
        scene, prior=PosePrior(np.zeros(3), 100.0, heading_deg=heading, heading_tolerance_deg=20)
    )
    away = retrieve(
        scene, prior=PosePrior(np.zeros(3), 100.0, heading_deg=heading + 180, heading_tolerance_deg=20)
    )
    assert towards.ranked[0].panorama_id == TRUE_PANORAMA
    assert towards.ranked[0].score == pytest.approx(result.ranked[0].score, abs=1e-6)
    assert away.ranked[0].score < 0.5 * result.ranked[0].score


def test_rerank_and_mean_descriptor_agree_on_the_easy_query(scene):
    reranked = retrieve(scene, RetrievalConfig(**{**CONFIG.__dict__, "rerank": True}))
    assert reranked.ranked[0].panorama_id == TRUE_PANORAMA
    assert 0 < reranked.ranked[0].score <= 1.0
    assert reranked.ranked[1].score < reranked.ranked[0].score
    mean = retrieve(scene, RetrievalConfig(**{**CONFIG.__dict__, "descriptor": "mean"}))
    assert mean.ranked[0].panorama_id == TRUE_PANORAMA


def test_stored_index_is_used_when_the_geometry_matches(scene):
    source, query, features, _ = scene
    geometry = geometry_for_camera(CAMERA, FACE, True, CONFIG)
    encoder = build_encoder("vlad", CONFIG, source.keypoints.descriptors)
    stored = build_window_index(source.keypoints, geometry, encoder)
    with_stored = ConstructedMap(source.keypoints, source.panorama_poses, CONFIG, stored=stored)
    retriever = Retriever(with_stored, FixedFeatures(features), CONFIG)
    assert retriever.window_index(geometry) is stored
    assert retriever.retrieve(query).ranked[0].panorama_id == TRUE_PANORAMA
    other = Retriever(
        with_stored, FixedFeatures(features), RetrievalConfig(**{**CONFIG.__dict__, "descriptor": "mean"})
    )
    assert other.window_index(geometry) is not stored


def test_query_keypoints_outside_the_map_coverage_are_ignored(scene):
    source, query, features, n_seen = scene
    retriever = Retriever(source, FixedFeatures(features), CONFIG)
    assert len(retriever.query_descriptors(query, features)) == n_seen  # the 40 clutter rows are above 10 deg
    edges, coverage = source.elevation_coverage
    assert covered_elevation_band(edges, coverage, 0.2) == (-90.0, 10.0)
    assert covered_elevation_band(edges, coverage, 0.0) == (-90.0, 90.0)


def test_query_descriptors_of_another_backend_are_a_typed_error(scene):
    source, query, features, _ = scene
    other = Features(features.keypoints, features.scores, features.descriptors[:, :16])
    with pytest.raises(MapDatabaseError, match="16 dimensions"):
        Retriever(source, FixedFeatures(other), CONFIG).retrieve(query)


def test_mutual_nearest_neighbours_count():
    a = np.eye(4, dtype=np.float32)
    b = np.eye(4, dtype=np.float32)[[2, 0]]
    assert mutual_nn_count(a, b, 0.5) == 2
    assert mutual_nn_count(a, b, 1.5) == 0
    assert mutual_nn_count(a, b[:0], 0.5) == 0


def test_retrieval_runs_faiss_on_one_thread_in_whichever_thread_calls_it(scene):
    import threading

    import faiss

    seen: dict = {}

    def in_a_new_thread():  # OpenMP's thread count is per calling thread: a new one starts at the default
        seen["before"] = faiss.omp_get_max_threads()
        seen["ranked"] = [c.panorama_id for c in retrieve(scene).ranked]
        seen["after"] = faiss.omp_get_max_threads()

    worker = threading.Thread(target=in_a_new_thread)
    worker.start()
    worker.join()
    assert seen["ranked"] == [c.panorama_id for c in retrieve(scene).ranked]
    assert seen["after"] == 1
    if seen["before"] == 1:
        pytest.skip("OpenMP starts at one thread on this machine: nothing for one_faiss_thread to change")
