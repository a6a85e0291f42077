"""Coarse retrieval: top-K panoramas by their best sliding window, then top-K' by covisibility."""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from app.config import RetrievalConfig
from app.errors import MapDatabaseError
from app.features.base import FeatureBackend, Features
from app.geometry import map_up_direction
from app.io.types import PinholeCamera
from app.projection.hec import panorama_pixels_to_directions
from app.retrieval.descriptors import GlobalEncoder, build_encoder, normalize_local_descriptors
from app.retrieval.heading import column_azimuths_deg, nearest_window, query_azimuth_offsets_deg, vote_heading
from app.retrieval.index import PanoramaKeypoints, WindowIndex, build_window_index, panorama_memberships
from app.retrieval.query import QueryImage
from app.retrieval.selection import (
    panoramas_in_prior,
    select_by_covisibility,
    window_headings_deg,
    windows_in_prior,
)
from app.retrieval.sequence import EarlierRanking, fuse_with_earlier_frames
from app.retrieval.verification import promote_verified, verify_candidate
from app.retrieval.windows import WindowGeometry, geometry_for_camera
from app.types import Candidate, PosePrior

# Settings that decide the content of a window index (the others only change how it is searched).
_INDEX_FIELDS = ("descriptor", "power_norm_alpha", "pca_dim", "window_stride_px")
_VOCABULARY_FIELDS = ("vocabulary_size", "kmeans_iterations", "kmeans_max_training_points", "seed")


class RetrievalSource(Protocol):
    """What the retriever needs from a map database (app.mapdb.MapDatabase provides it)."""

    panorama_poses: np.ndarray
    face_px: int
    hec: bool
    retrieval_config: RetrievalConfig
    elevation_coverage: tuple[np.ndarray, np.ndarray]  # (bin edges deg (B+1,), valid fraction (B,))

    def map_keypoints(self) -> PanoramaKeypoints: ...

    def panorama_keypoint_points(self, k: int, rows: np.ndarray | None = None) -> np.ndarray: ...

    def stored_window_index(self) -> WindowIndex | None: ...


@dataclass
class RetrievalResult:
    ranked: list[Candidate]  # top-K by similarity (for Recall@K)
    selected: list[Candidate]  # top-K' of the largest covisibility cluster
    geometry: WindowGeometry
    query_features: Features
    timings_ms: dict[str, float] = field(default_factory=dict)
    # This frame's own ranking (what later frames of a stream fuse with); None: ``ranked`` is it.
    frame_ranked: list[Candidate] | None = None

    @property
    def own_ranking(self) -> list[Candidate]:
        return self.ranked if self.frame_ranked is None else self.frame_ranked

    def window_columns(self, window: int) -> tuple[int, int]:
        return self.geometry.columns(window)


@dataclass(frozen=True)
class _QueryKeypoints:
    keypoints: np.ndarray  # (n, 2) working-image pixels within the map's covered elevations
    elevations: np.ndarray  # (n,) deg
    descriptors: np.ndarray  # (n, D) unit


def query_elevations_deg(keypoints: np.ndarray, camera: PinholeCamera) -> np.ndarray:
    """Viewing elevation (deg above the horizon) of query keypoints, for a level camera (y down)."""
    right = (keypoints[:, 0] - camera.cx) / camera.fx
    down = (keypoints[:, 1] - camera.cy) / camera.fy
    return np.degrees(np.arctan2(-down, np.hypot(right, 1.0)))


def covered_elevation_band(
    edges: np.ndarray, coverage: np.ndarray, min_coverage: float
) -> tuple[float, float]:
    """(low, high) elevations of the bins where the map's panoramas have >= min_coverage valid pixels."""
    covered = np.flatnonzero(coverage >= min_coverage)
    if min_coverage <= 0 or len(covered) == 0:
        return -90.0, 90.0
    return float(edges[covered[0]]), float(edges[covered[-1] + 1])


def mutual_nn_count(query: np.ndarray, reference: np.ndarray, min_similarity: float) -> int:
    """Mutual nearest neighbours (cosine, unit vectors) with similarity >= min_similarity."""
    if len(query) == 0 or len(reference) == 0:
        return 0
    similarity = query @ reference.T
    forward = np.argmax(similarity, axis=1)
    backward = np.argmax(similarity, axis=0)
    mutual = backward[forward] == np.arange(len(query))
    good = similarity[np.arange(len(query)), forward] >= min_similarity
    return int(np.count_nonzero(mutual & good))


class Retriever:
    """Candidate panoramas for a query image; thread-safe (a lock guards the caches)."""

    def __init__(
        self, db: RetrievalSource, backend: FeatureBackend, config: RetrievalConfig | None = None
    ) -> None:
        self.db = db
        self.backend = backend
        self.config = config or db.retrieval_config
        self._lock = threading.Lock()
        self._indices: dict[tuple, WindowIndex] = {}
        self._encoders: dict[tuple, GlobalEncoder] = {}
        self._headings: dict[tuple, np.ndarray] = {}
        self.positions = np.asarray(db.panorama_poses[:, :3, 3], np.float64)
        self.up = map_up_direction(np.asarray(db.panorama_poses))

    # ---- indices -------------------------------------------------------------------------------------
    def window_index(self, geometry: WindowGeometry) -> WindowIndex:
        """The window index of this geometry and descriptor settings (cached; built unless stored)."""
        key = (geometry.key, *(getattr(self.config, f) for f in _INDEX_FIELDS + _VOCABULARY_FIELDS))
        with self._lock:
            if key in self._indices:
                return self._indices[key]
            stored = self.db.stored_window_index()
            if stored is not None and stored.geometry == geometry and self._same_settings(_INDEX_FIELDS):
                index = stored
            else:
                index = build_window_index(
                    self.db.map_keypoints(),
                    geometry,
                    self._encoder(stored),
                    self.config.pca_dim,
                    # The map's storage choice holds for the indices derived from it too.
                    stored.precision if stored is not None else self.config.index_precision,
                )
            self._indices[key] = index
            return index

    def _same_settings(self, names: tuple[str, ...]) -> bool:
        stored = self.db.retrieval_config
        return all(getattr(stored, n) == getattr(self.config, n) for n in names + _VOCABULARY_FIELDS)

    def _encoder(self, stored: WindowIndex | None) -> GlobalEncoder:
        """A fresh encoder (PCA untrained) reusing the stored vocabulary when its settings match."""
        keypoints = self.db.map_keypoints()
        reuse = self.config.descriptor == "vlad" and stored is not None and stored.encoder.kind == "vlad"
        if reuse and stored is not None and self._same_settings(()):
            return GlobalEncoder(
                "vlad", stored.encoder.local_dim, stored.encoder.vocabulary, self.config.power_norm_alpha
            )
        key = (self.config.descriptor, *(getattr(self.config, f) for f in _VOCABULARY_FIELDS))
        if key not in self._encoders:
            # The vocabulary's training sample, drawn as train_vocabulary would: the map is read per panorama.
            sample = keypoints.descriptor_sample(self.config.kmeans_max_training_points, self.config.seed)
            if len(sample) == 0:
                raise MapDatabaseError("the map database holds no local features to retrieve with")
            self._encoders[key] = build_encoder(self.config.descriptor, self.config, sample)
        base = self._encoders[key]
        return GlobalEncoder(base.kind, base.local_dim, base.vocabulary, base.power_norm_alpha)

    def window_headings(self, geometry: WindowGeometry) -> np.ndarray:
        """Map-frame heading (deg) of every window centre of every panorama, (N, n_windows) (cached)."""
        with self._lock:
            if geometry.key not in self._headings:
                directions = self.window_directions(geometry)
                self._headings[geometry.key] = window_headings_deg(self.db.panorama_poses, directions)
            return self._headings[geometry.key]

    def window_directions(self, geometry: WindowGeometry) -> np.ndarray:
        """(n_windows, 3) panorama-frame direction of every window's centre at the horizon row."""
        centres = geometry.centre_columns()
        rows = np.full(len(centres), 0.5 * geometry.face_px - 0.5)
        return panorama_pixels_to_directions(centres, rows, geometry.face_px, self.db.hec)

    # ---- query ---------------------------------------------------------------------------------------
    def extract(self, query: QueryImage) -> Features:
        return self.backend.extract(query.gray, self.config.query_max_keypoints)

    def query_descriptors(self, query: QueryImage, features: Features) -> np.ndarray:
        """Normalized query descriptors of the keypoints within the elevations the map covers."""
        return self._encode(query, features).descriptors

    def _encode(self, query: QueryImage, features: Features) -> _QueryKeypoints:
        edges, coverage = self.db.elevation_coverage
        low, high = covered_elevation_band(edges, coverage, self.config.min_row_coverage)
        elevations = query_elevations_deg(features.keypoints, query.camera_scaled)
        keep = (elevations >= low) & (elevations <= high)
        descriptors = normalize_local_descriptors(features.descriptors[keep])
        map_dim = self.db.map_keypoints().descriptor_dim
        if descriptors.shape[1] != map_dim:
            raise MapDatabaseError(
                f"query descriptors have {descriptors.shape[1]} dimensions, the map's {map_dim}: "
                f"backend {getattr(self.backend, 'name', '?')!r} is not the one the map was built with"
            )
        return _QueryKeypoints(features.keypoints[keep], elevations[keep], descriptors)

    def retrieve(
        self,
        query: QueryImage,
        prior: PosePrior | None = None,
        top_k: int | None = None,
        top_k_prime: int | None = None,
        features: Features | None = None,
        earlier: Sequence[EarlierRanking] = (),
    ) -> RetrievalResult:
        """Encode the query, search the windows the prior allows, vote headings, fuse with ``earlier``
        frames of a stream (their rankings and odometry), select by covisibility; ``features``: the
        query's on ``query.gray`` when the caller has them."""
        timings: dict[str, float] = {}
        start = time.perf_counter()
        top_k = self.config.top_k if top_k is None else int(top_k)
        top_k_prime = self.config.top_k_prime if top_k_prime is None else int(top_k_prime)
        geometry = geometry_for_camera(query.camera_scaled, self.db.face_px, self.db.hec, self.config)
        index = self.window_index(geometry)
        timings["retrieval_index"] = (time.perf_counter() - start) * 1e3

        tic = time.perf_counter()
        if features is None:
            features = self.extract(query)
        timings["retrieval_features"] = (time.perf_counter() - tic) * 1e3

        tic = time.perf_counter()
        encoded = self._encode(query, features)
        in_prior = panoramas_in_prior(self.positions, prior)
        allowed = windows_in_prior(self.window_headings(geometry), prior) & in_prior[:, None]
        hits = self._search(index, encoded, allowed, top_k, geometry)
        headings: dict[int, float] = {}
        if self.config.heading_vote and hits:
            hits, headings = self._vote_headings(hits, encoded, query.camera_scaled, geometry, allowed)
        if self.config.verify_candidates > 0 and hits:
            tic_verify = time.perf_counter()
            hits = self._verify(hits, encoded, query.camera_scaled, geometry, headings)
            timings["retrieval_verify"] = (time.perf_counter() - tic_verify) * 1e3
        ranked = [
            Candidate(
                panorama_id=p,
                score=s,
                position=self.positions[p].copy(),
                window=w,
                heading_deg=headings.get(p),
            )
            for p, w, s in hits
        ]
        frame_ranked = None
        if earlier and ranked and self.config.sequence_support_m is not None:
            frame_ranked = ranked
            ranked = fuse_with_earlier_frames(
                ranked,
                self.candidate_directions(ranked, geometry),
                earlier,
                self.up,
                self.config.sequence_support_m,
            )
        selected = self._select(ranked, top_k_prime)
        timings["retrieval_search"] = (time.perf_counter() - tic) * 1e3
        return RetrievalResult(ranked, selected, geometry, features, timings, frame_ranked)

    def candidate_directions(self, ranked: Sequence[Candidate], geometry: WindowGeometry) -> np.ndarray:
        """(len(ranked), 3) map-frame viewing direction of each candidate: its voted heading, else its
        window's centre (at the horizon row)."""
        window_local = self.window_directions(geometry)
        directions = []
        for candidate in ranked:
            if candidate.heading_deg is not None:
                heading = np.radians(candidate.heading_deg)
                local = np.array([np.cos(heading), np.sin(heading), 0.0])
            else:
                local = window_local[candidate.window]
            directions.append(self.db.panorama_poses[candidate.panorama_id][:3, :3] @ local)
        return np.array(directions)

    def _search(
        self,
        index: WindowIndex,
        encoded: _QueryKeypoints,
        allowed: np.ndarray,
        top_k: int,
        geometry: WindowGeometry,
    ) -> list[tuple[int, int, float]]:
        n_candidates = min(top_k, int(np.count_nonzero(allowed.any(axis=1))))
        if len(encoded.descriptors) == 0 or n_candidates == 0:
            return []
        hits = index.search(index.encoder.encode_one(encoded.descriptors), allowed, n_candidates)
        if self.config.rerank and hits:
            hits = self._rerank(hits, encoded.descriptors, geometry)
        return hits

    def _select(self, ranked: list[Candidate], top_k_prime: int) -> list[Candidate]:
        if self.config.clustering:
            return select_by_covisibility(
                ranked, top_k_prime, self.config.cluster_eps_m, self.config.cluster_min_weight
            )
        return ranked[:top_k_prime]

    def _vote_headings(
        self,
        hits: list[tuple[int, int, float]],
        encoded: _QueryKeypoints,
        camera: PinholeCamera,
        geometry: WindowGeometry,
        allowed: np.ndarray,
    ) -> tuple[list[tuple[int, int, float]], dict[int, float]]:
        """The first hits re-ranked by heading votes at their voted window, the rest below; voted headings."""
        descriptors, elevations = encoded.descriptors, encoded.elevations
        offsets = query_azimuth_offsets_deg(encoded.keypoints, camera)
        window_azimuths = column_azimuths_deg(geometry.centre_columns(), geometry.face_px, self.db.hec)
        tolerance = self.config.heading_vote_elevation_tol_deg
        band = (elevations.min() - tolerance, elevations.max() + tolerance)
        keypoints = self.db.map_keypoints()
        voted, headings = [], {}
        head = hits[: self.config.heading_vote_candidates]
        keypoints.prefetch(panorama for panorama, _, _ in head)
        for rank, (panorama, _, _) in enumerate(head):  # loop over <= heading_vote_candidates panoramas
            columns, map_elevations, map_descriptors = keypoints.of_panorama(panorama)
            inside = (map_elevations >= band[0]) & (map_elevations <= band[1])  # others cannot vote
            vote = vote_heading(
                descriptors,
                offsets,
                elevations,
                map_descriptors[inside],
                column_azimuths_deg(columns[inside], geometry.face_px, self.db.hec),
                map_elevations[inside],
                self.config.heading_vote_bin_deg,
                tolerance,
            )
            window = nearest_window(window_azimuths, vote.heading_deg, allowed[panorama])
            headings[panorama] = vote.heading_deg
            voted.append((vote.votes / len(descriptors), -rank, panorama, window))
        voted.sort(reverse=True)
        tail = hits[len(head) :]
        if tail:  # keep the unvoted tail's order, below every voted hit (scores stay comparable weights)
            lowest = max(min(v[0] for v in voted), 1e-6)
            top = max(max(t[2] for t in tail), 1e-9)
            tail = [(p, w, float(s) * lowest / top * 0.999) for p, w, s in tail]
        return [(p, w, float(s)) for s, _, p, w in voted] + tail, headings

    def _verify(
        self,
        hits: list[tuple[int, int, float]],
        encoded: _QueryKeypoints,
        camera: PinholeCamera,
        geometry: WindowGeometry,
        headings: dict[int, float],
    ) -> list[tuple[int, int, float]]:
        """``hits`` with the first ``verify_candidates`` verified: PnP inliers of their mutual-NN matches
        with the panorama's keypoints near the query's heading (promote_verified orders them)."""
        keypoints = self.db.map_keypoints()
        window_azimuths = column_azimuths_deg(geometry.centre_columns(), geometry.face_px, self.db.hec)
        half_width = np.degrees(np.arctan(0.5 * camera.width / camera.fx))  # half the camera's HFOV
        reach = half_width + self.config.verify_azimuth_margin_deg
        elevations = encoded.elevations
        tolerance = self.config.heading_vote_elevation_tol_deg
        band = (elevations.min() - tolerance, elevations.max() + tolerance)
        head = hits[: self.config.verify_candidates]
        scored: list[int] = []
        for panorama, window, _ in head:  # loop over <= verify_candidates panoramas
            columns, map_elevations, map_descriptors = keypoints.of_panorama(panorama)
            heading = headings.get(panorama, float(window_azimuths[window]))
            azimuths = column_azimuths_deg(columns, geometry.face_px, self.db.hec)
            off = np.abs(np.mod(azimuths - heading + 180.0, 360.0) - 180.0)
            near = (off <= reach) & (map_elevations >= band[0]) & (map_elevations <= band[1])
            rows = np.flatnonzero(near)
            points = self.db.panorama_keypoint_points(panorama, rows)
            found = verify_candidate(
                encoded.keypoints,
                encoded.descriptors,
                map_descriptors[rows],
                points,
                camera,
                self.config.verify_threshold_deg,
                self.config.verify_ransac_iterations,
            )
            scored.append(found.inliers)
        return promote_verified(hits, scored, self.config.verify_noise_sigmas)

    def _rerank(
        self, hits: list[tuple[int, int, float]], descriptors: np.ndarray, geometry: WindowGeometry
    ) -> list[tuple[int, int, float]]:
        """Re-score hits by mutual-NN matches with their best window / query keypoints (ties: old order)."""
        keypoints = self.db.map_keypoints()
        rescored = []
        for rank, (panorama, window, _) in enumerate(hits):  # loop over <= K candidates
            membership = panorama_memberships(keypoints, geometry, panorama)
            _, _, map_descriptors = keypoints.of_panorama(panorama)
            in_window = membership[window].indices
            count = mutual_nn_count(
                descriptors, map_descriptors[in_window], self.config.rerank_min_similarity
            )
            rescored.append((count / len(descriptors), -rank, panorama, window))
        rescored.sort(reverse=True)
        return [(p, w, float(s)) for s, _, p, w in rescored]
