"""Relocalization: preprocessing -> retrieval -> 2D-3D association -> PnP; a pose only past the gate."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Protocol

import numpy as np

from app.caching import RecentCache
from app.config import STAGE1_UPSAMPLE_BY_BACKEND, LocalizationConfig, RetrievalConfig
from app.errors import LidarRelocError, MapDatabaseError
from app.features import get_backend
from app.features.base import FeatureBackend, Features
from app.geometry import headings_about_up_deg, map_up_direction, rigid_pose_problem
from app.io.types import PinholeCamera
from app.localization.gate import GateModel, load_gate
from app.localization.lifting import covisibility_mask, lift_to_3d, subpixel_points
from app.localization.matching import Matches, MatchImage, two_stage_match
from app.localization.pnp import MIN_CORRESPONDENCES, PnPResult, estimate_pose, validate_camera
from app.localization.views import (
    MapView,
    PanoramaWindowView,
    Refiner,
    ViewImage,
    view_consistency,
)
from app.retrieval.query import preprocess_query
from app.retrieval.retriever import RetrievalResult, Retriever, covered_elevation_band, query_elevations_deg
from app.retrieval.selection import tracking_candidates, windows_in_prior
from app.retrieval.sequence import EarlierRanking
from app.retrieval.windows import camera_elevation_band_deg, geometry_for_camera
from app.types import Candidate, PosePrior, Reason, RelocalizationResult, Status


class MapPoints(Protocol):
    points_xyz: np.ndarray
    covisibility: np.ndarray
    n_panoramas: int


@dataclass
class ViewTrace:
    """One view's image, 2D-2D matches, their map points (-1 unlifted), kept mask, 3D positions."""

    view: ViewImage
    candidate: Candidate | None
    matches: Matches
    point_ids: np.ndarray
    kept: np.ndarray
    positions: np.ndarray  # (M, 3) map coordinates used for PnP (NaN where not kept)


@dataclass
class FineTrace:
    rounds: list[list[ViewTrace]] = field(default_factory=list)
    pnp: list[PnPResult] = field(default_factory=list)


@dataclass(frozen=True)
class Correspondences:
    """2D query pixels (full resolution, distorted as observed), their map point ids and 3D positions."""

    query_xy: np.ndarray
    point_ids: np.ndarray
    positions: np.ndarray

    def __len__(self) -> int:
        return len(self.point_ids)


def _elapsed_ms(start: float) -> float:
    return (time.perf_counter() - start) * 1e3


def read_only(features: Features) -> Features:
    """``features`` with its arrays made read-only: shared between queries once cached."""
    for array in (features.keypoints, features.scores, features.descriptors):
        array.flags.writeable = False
    return features


def correspondences_from_view(
    matcher: FeatureBackend,
    query: MatchImage,
    view: ViewImage,
    points: MapPoints,
    config: LocalizationConfig,
    timings: dict[str, float],
    map_features: RecentCache | None = None,
) -> ViewTrace:
    """Two-stage matches of the query and one map view, lifted to 3D; ``map_features`` caches the view's
    stage-1 features by its key (extraction is deterministic, so a cached view matches as a fresh one)."""
    tic = time.perf_counter()
    view_image = MatchImage.at_scale(view.image, view.working_scale, view.features)
    if view_image.features is None and map_features is not None and view.key is not None:
        key = (*view.key, view.working_scale, config.max_keypoints)
        features = map_features.get(
            key, lambda: read_only(matcher.extract_map(view_image.working, config.max_keypoints))
        )
        view_image = replace(view_image, features=features)
    matches = two_stage_match(matcher, query, view_image, config)
    timings["matching"] = timings.get("matching", 0.0) + _elapsed_ms(tic)
    tic = time.perf_counter()
    point_ids = lift_to_3d(matches.map_xy, view.point_index, config.lift_radius_px)
    kept = point_ids >= 0
    if config.covisibility_filter and kept.any():
        threshold = min(config.min_covisibility, int(points.n_panoramas))
        kept[kept] = covisibility_mask(point_ids[kept], points.covisibility, threshold)
    if config.subpixel_lift and view.project is not None:
        positions = subpixel_points(
            matches.map_xy,
            np.where(kept, point_ids, -1),
            view.point_index,
            view.project,
            points.points_xyz,
            config.subpixel_radius_px,
            config.subpixel_neighbours,
            config.subpixel_band_m,
            config.subpixel_band_rel,
        )
    else:
        positions = np.full((len(point_ids), 3), np.nan)
        positions[kept] = points.points_xyz[point_ids[kept]]
    timings["lifting"] = timings.get("lifting", 0.0) + _elapsed_ms(tic)
    return ViewTrace(view, None, matches, point_ids, kept, positions)


def gather(traces: list[ViewTrace]) -> Correspondences:
    if not traces or not any(t.kept.any() for t in traces):
        return Correspondences(np.zeros((0, 2)), np.zeros((0,), np.int64), np.zeros((0, 3)))
    query_xy = np.concatenate([t.matches.query_xy[t.kept] for t in traces])
    point_ids = np.concatenate([t.point_ids[t.kept] for t in traces])
    positions = np.concatenate([t.positions[t.kept] for t in traces])
    # The same query keypoint matched to the same map point through two candidates counts once.
    keys = np.column_stack([np.rint(query_xy).astype(np.int64), point_ids])
    _, first = np.unique(keys, axis=0, return_index=True)
    first = np.sort(first)
    return Correspondences(query_xy[first], point_ids[first], positions[first])


def view_inliers(round_traces: list[ViewTrace], trace: ViewTrace, pnp: PnPResult | None) -> np.ndarray:
    """(M,) bool: ``trace``'s kept matches among ``pnp``'s inliers (pnp solved gather(round_traces))."""
    inliers = np.zeros(len(trace.point_ids), bool)
    if pnp is None or not pnp.success or not trace.kept.any():
        return inliers
    solved = gather(round_traces)
    if len(solved) != len(pnp.inlier_mask):
        return inliers
    mask = pnp.inlier_mask
    used = {
        (int(x), int(y), int(k))
        for (x, y), k in zip(
            np.rint(solved.query_xy[mask]).astype(np.int64), solved.point_ids[mask], strict=True
        )
    }
    kept = np.flatnonzero(trace.kept)
    pixels = np.rint(trace.matches.query_xy[kept]).astype(np.int64)
    inliers[kept] = [
        (int(x), int(y), int(k)) in used for (x, y), k in zip(pixels, trace.point_ids[kept], strict=True)
    ]
    return inliers


def _viewpoints(traces: list[ViewTrace]) -> list[np.ndarray]:
    if any(t.view.viewpoint is None for t in traces):
        return []
    return [t.view.viewpoint for t in traces if t.kept.any() and t.view.viewpoint is not None]


def views_up(viewpoints: list[np.ndarray]) -> np.ndarray | None:
    """The map's up where the views were taken (their mean -y: a viewpoint is a level camera); None: none."""
    if not viewpoints:
        return None
    up = np.mean([-np.asarray(v, np.float64)[:3, 1] for v in viewpoints], axis=0)
    norm = float(np.linalg.norm(up))
    return up / norm if norm > 1e-9 else None


def _not_localized(
    reason: Reason, candidates: list[Candidate], n_correspondences: int = 0, pnp: PnPResult | None = None
) -> RelocalizationResult:
    return RelocalizationResult(
        status=Status.not_localized,
        reason=reason,
        n_correspondences=n_correspondences,
        inliers=pnp.n_inliers if pnp else 0,
        inlier_ratio=pnp.inlier_ratio if pnp else 0.0,
        reprojection_error_px=pnp.median_inlier_error_px if pnp else None,
        candidates=list(candidates),
    )


def consistent_with_views(
    T_map_camera: np.ndarray, viewpoints: list[np.ndarray], config: LocalizationConfig
) -> bool:
    """True when the pose could have seen one of the views (distance, heading, tilt bounds; none: True)."""
    if not viewpoints:
        return True
    bounds = (config.max_view_distance_m, config.max_view_angle_deg, config.max_tilt_deg)
    for viewpoint in viewpoints:
        measured = view_consistency(T_map_camera, viewpoint)
        if all(bound is None or value <= bound for value, bound in zip(measured, bounds, strict=True)):
            return True
    return False


def pose_within_prior(
    T_map_camera: np.ndarray, prior: PosePrior, up: np.ndarray, margin_m: float = 0.0, margin_deg: float = 0.0
) -> bool:
    """Whether the pose lies within the prior's radius and heading tolerance (plus margins) about ``up``."""
    T = np.asarray(T_map_camera, np.float64)
    if (
        np.linalg.norm(T[:3, 3] - np.asarray(prior.position, np.float64).reshape(3))
        > prior.radius_m + margin_m
    ):
        return False
    if prior.heading_deg is None:
        return True
    heading = headings_about_up_deg(T[:3, 2], up).reshape(1)
    widened = replace(prior, heading_tolerance_deg=prior.heading_tolerance_deg + margin_deg)
    return bool(windows_in_prior(heading, widened)[0])  # the test retrieval applies to its windows


@dataclass(frozen=True)
class Rivalry:
    supporting_inliers: int
    rival_inliers: int
    rival_distance_m: float | None

    def ambiguous(self, config: LocalizationConfig) -> bool:
        return self.rival_inliers >= config.rival_min_inliers and self.rival_inliers > self.supporting_inliers


def view_rivalry(
    traces: list[ViewTrace], T_map_camera: np.ndarray, camera: PinholeCamera, config: LocalizationConfig
) -> Rivalry:
    """Best single-view inliers near the pose and away from it (look-alike places, docs/decisions.md)."""
    supporting, rival, rival_at = 0, 0, None
    rival_distance_m = config.rival_distance_m
    assert rival_distance_m is not None  # callers check it: None turns the test off
    for trace in traces:
        correspondences = gather([trace])
        if len(correspondences) < max(MIN_CORRESPONDENCES, config.rival_min_inliers):
            continue
        pnp = estimate_pose(
            correspondences.query_xy,
            correspondences.positions,
            camera,
            config,
            seek_inliers=config.rival_min_inliers,
            up=views_up([v] if (v := getattr(trace.view, "viewpoint", None)) is not None else []),
        )
        if not pnp.success or pnp.T_map_camera is None:
            continue
        distance = float(np.linalg.norm(pnp.T_map_camera[:3, 3] - T_map_camera[:3, 3]))
        if distance <= rival_distance_m:
            supporting = max(supporting, pnp.n_inliers)
        elif pnp.n_inliers > rival:
            rival, rival_at = pnp.n_inliers, distance
    return Rivalry(supporting, rival, rival_at)


def gate_decision(
    inliers: int,
    inlier_ratio: float,
    n_correspondences: int,
    config: LocalizationConfig,
    gate: GateModel | None,
) -> tuple[Reason | None, float | None]:
    """(refusal reason or None, confidence or None): the calibrated gate if any, else the thresholds."""
    confidence = None if gate is None else gate.confidence(inliers, inlier_ratio, n_correspondences)
    if gate is not None and confidence is not None and config.gate == "auto":
        threshold = gate.threshold if config.min_confidence is None else config.min_confidence
        return (None if confidence >= threshold else Reason.low_confidence), confidence
    if inliers < config.min_inliers or inlier_ratio < config.min_inlier_ratio:
        return Reason.too_few_inliers, confidence
    return None, confidence


def _solve(
    correspondences: Correspondences,
    camera: PinholeCamera,
    config: LocalizationConfig,
    candidates: list[Candidate],
    timings: dict[str, float],
    trace: FineTrace,
    viewpoints: list[np.ndarray],
    gate: GateModel | None = None,
) -> tuple[RelocalizationResult, PnPResult | None]:
    """PnP and the decision; runs from 4 correspondences so that a refiner gets a start pose."""
    n = len(correspondences)
    if n < MIN_CORRESPONDENCES:
        return _not_localized(Reason.too_few_matches, candidates, n), None
    tic = time.perf_counter()
    pnp = estimate_pose(
        correspondences.query_xy, correspondences.positions, camera, config, up=views_up(viewpoints)
    )
    timings["pnp"] = timings.get("pnp", 0.0) + _elapsed_ms(tic)
    trace.pnp.append(pnp)
    if n < config.min_inliers and (gate is None or config.gate != "auto"):
        return _not_localized(Reason.too_few_matches, candidates, n, pnp), pnp
    if not pnp.success or pnp.T_map_camera is None:
        return _not_localized(Reason.pnp_failed, candidates, n, pnp), pnp
    refused, confidence = gate_decision(pnp.n_inliers, pnp.inlier_ratio, n, config, gate)
    if refused is not None:
        return replace(_not_localized(refused, candidates, n, pnp), confidence=confidence), pnp
    if not consistent_with_views(pnp.T_map_camera, viewpoints, config):
        return replace(_not_localized(Reason.pnp_failed, candidates, n, pnp), confidence=confidence), pnp
    result = RelocalizationResult(
        status=Status.localized,
        T_map_camera=pnp.T_map_camera,
        inliers=pnp.n_inliers,
        n_correspondences=n,
        inlier_ratio=pnp.inlier_ratio,
        reprojection_error_px=pnp.median_inlier_error_px,
        covariance=pnp.covariance,
        confidence=confidence,
        candidates=list(candidates),
    )
    return result, pnp


def enough_to_stop(
    traces: list[ViewTrace], camera: PinholeCamera, config: LocalizationConfig, timings: dict[str, float]
) -> bool:
    if config.early_exit_inliers is None:
        return False
    correspondences = gather(traces)
    if len(correspondences) < max(MIN_CORRESPONDENCES, config.early_exit_inliers):
        return False
    tic = time.perf_counter()
    viewpoints = _viewpoints(traces)
    pnp = estimate_pose(
        correspondences.query_xy,
        correspondences.positions,
        camera,
        config,
        seek_inliers=config.early_exit_inliers,
        up=views_up(viewpoints),
    )
    timings["early_exit"] = timings.get("early_exit", 0.0) + _elapsed_ms(tic)
    return (
        pnp.success
        and pnp.T_map_camera is not None
        and pnp.n_inliers >= config.early_exit_inliers
        and consistent_with_views(pnp.T_map_camera, viewpoints, config)
    )


def fine_localize(
    query: MatchImage,
    camera: PinholeCamera,
    candidates: list[Candidate],
    view: MapView,
    points: MapPoints,
    matcher: FeatureBackend,
    config: LocalizationConfig | None = None,
    refiner: Refiner | None = None,
    timings: dict[str, float] | None = None,
    trace: FineTrace | None = None,
    gate: GateModel | None = None,
    map_features: RecentCache | None = None,
) -> RelocalizationResult:
    """One PnP over all candidates' correspondences, then the refiner; ``query`` in ``camera``'s pixels;
    ``map_features``: the map views' stage-1 features kept from earlier queries."""
    config = config or LocalizationConfig()
    timings = {} if timings is None else timings
    trace = FineTrace() if trace is None else trace
    validate_camera(camera)
    if not candidates:
        return _not_localized(Reason.no_candidate, [])
    traces: list[ViewTrace] = []
    for candidate in candidates:
        tic = time.perf_counter()
        image = view.for_candidate(candidate)
        timings["views"] = timings.get("views", 0.0) + _elapsed_ms(tic)
        if image is None:
            continue
        traces.append(correspondences_from_view(matcher, query, image, points, config, timings, map_features))
        traces[-1].candidate = candidate
        if len(traces) < len(candidates) and enough_to_stop(traces, camera, config, timings):
            break
    trace.rounds.append(traces)
    result, pnp = _solve(
        gather(traces), camera, config, candidates, timings, trace, _viewpoints(traces), gate
    )
    if (
        result.localized
        and result.T_map_camera is not None
        and config.rival_distance_m is not None
        and len(traces) > 1
    ):
        tic = time.perf_counter()
        rivalry = view_rivalry(traces, result.T_map_camera, camera, config)
        timings["rivals"] = _elapsed_ms(tic)
        if rivalry.ambiguous(config):
            return _not_localized(Reason.ambiguous, candidates, result.n_correspondences, pnp)
    if refiner is not None and result.localized and result.T_map_camera is not None:
        tic = time.perf_counter()
        refined_pose = refiner.refine(result.T_map_camera, query.full, camera, view)
        timings["refine"] = _elapsed_ms(tic)
        if refined_pose is not None:
            result.T_map_camera = refined_pose
    return result


class Relocalizer:
    """Relocalizes camera images in one map database (thread-safe); backend None: the database's own."""

    def __init__(
        self,
        db,
        backend: FeatureBackend | str | None = None,
        config: LocalizationConfig | None = None,
        retrieval_config: RetrievalConfig | None = None,
        matcher: FeatureBackend | None = None,
        refiner: Refiner | None = None,
    ) -> None:
        built_with = str(db.manifest["backend"])
        if backend is None or isinstance(backend, str):  # by name: with the model folder the map carries
            backend = get_backend(backend or built_with, model_dir=getattr(db, "feature_model_dir", None))
        if backend.name != built_with:
            raise MapDatabaseError(
                f"the map was built with the {built_with!r} backend; retrieval with "
                f"{backend.name!r} would compare unrelated descriptors",
                source=str(db.root),
            )
        self.db = db
        self.backend = backend
        self.matcher = matcher or backend
        self.config = config or LocalizationConfig()
        if self.config.stage1_upsample is None:
            upsample = STAGE1_UPSAMPLE_BY_BACKEND.get(getattr(self.matcher, "name", ""), 1.0)
            self.config = replace(self.config, stage1_upsample=upsample)
        self.retriever = Retriever(db, backend, retrieval_config)
        self.refiner = refiner
        self.gate = load_gate(
            getattr(self.matcher, "model_dir", None)
        )  # the matcher's calibrated gate, if any
        self.up = map_up_direction(db.panorama_poses)  # headings of poses against a prior's heading
        capacity = self.config.map_feature_cache
        self.map_features = RecentCache(capacity) if capacity > 0 else None

    def _view(self, query, window_columns) -> MapView:
        upsample = self.config.stage1_upsample
        assert upsample is not None  # resolved in __init__
        band = None
        if self.config.window_elevation_margin_deg is not None:
            low, high = camera_elevation_band_deg(query.camera_scaled)
            margin = self.config.window_elevation_margin_deg
            band = (low - margin, high + margin)
        # Stored features were extracted with the retrieval backend: usable only when it is the matcher.
        stored = self.config.stored_map_features and self.matcher is self.backend
        return PanoramaWindowView(self.db, window_columns, band, stored, working_scale=upsample)

    def _matchable(self, features: Features, camera_scaled: PinholeCamera, upsample: float = 1.0) -> Features:
        """The best ``max_keypoints`` query keypoints within the map's elevations."""
        edges, coverage = self.db.elevation_coverage
        low, high = covered_elevation_band(edges, coverage, self.retriever.config.min_row_coverage)
        elevation = query_elevations_deg((features.keypoints + 0.5) / upsample - 0.5, camera_scaled)
        keep = np.flatnonzero(
            (elevation >= low - self.config.query_elevation_margin_deg)
            & (elevation <= high + self.config.query_elevation_margin_deg)
        )
        keep = keep[np.argsort(-features.scores[keep], kind="stable")[: self.config.max_keypoints]]
        return features.subset(np.sort(keep))

    def check_prior(self, result: RelocalizationResult, prior: PosePrior | None) -> RelocalizationResult:
        if (
            prior is None
            or not result.localized
            or result.T_map_camera is None
            or self.config.prior_margin_m is None
        ):
            return result
        if pose_within_prior(
            result.T_map_camera, prior, self.up, self.config.prior_margin_m, self.config.prior_margin_deg
        ):
            return result
        return replace(
            result,
            status=Status.not_localized,
            reason=Reason.outside_prior,
            T_map_camera=None,
            covariance=None,
        )

    def relocalize(
        self,
        image: np.ndarray,
        camera: PinholeCamera,
        prior: PosePrior | None = None,
        top_k: int | None = None,
        top_k_prime: int | None = None,
    ) -> RelocalizationResult:
        """T_map_camera for ``image`` (H, W, 3 BGR or H, W gray, uint8), or not_localized with a reason."""
        return self.relocalize_detailed(image, camera, prior, top_k, top_k_prime)[0]

    def relocalize_detailed(
        self,
        image: np.ndarray,
        camera: PinholeCamera,
        prior: PosePrior | None = None,
        top_k: int | None = None,
        top_k_prime: int | None = None,
        earlier: Sequence[EarlierRanking] = (),
    ):
        """relocalize() plus retrieval and trace; a prior with a pose guess tracks (no retrieval);
        ``earlier``: a stream's earlier frames, whose rankings retrieval fuses (app/retrieval/sequence.py)."""
        start = time.perf_counter()
        timings: dict[str, float] = {}
        prior = self.tracking_prior(prior)
        query = preprocess_query(image, camera, face_px=self.db.face_px, hec=self.db.hec)
        timings["preprocess"] = _elapsed_ms(start)
        upsample = self.config.stage1_upsample
        assert upsample is not None  # resolved in __init__
        working = query.gray
        if upsample != 1.0:
            working = MatchImage.at_scale(
                query.original_gray, query.gray.shape[1] * upsample / query.original_gray.shape[1]
            ).working
        tic = time.perf_counter()
        if prior is not None and prior.tracking:
            retrieval = self._tracking_retrieval(
                query, prior, self.matcher.extract(working, self.config.max_keypoints)
            )
            timings["tracking_views"] = _elapsed_ms(tic)
            features = retrieval.query_features
        else:
            retrieval = self.retriever.retrieve(query, prior, top_k, top_k_prime, earlier=earlier)
            timings["retrieval"] = _elapsed_ms(tic)
            timings.update(retrieval.timings_ms)
            features = retrieval.query_features if self.matcher is self.backend and upsample == 1.0 else None
            if features is None:
                features = self.matcher.extract(working, self.config.max_keypoints)
        match_image = MatchImage(
            query.original_gray, working, self._matchable(features, query.camera_scaled, upsample)
        )
        trace = FineTrace()
        result = fine_localize(
            match_image,
            camera,
            retrieval.selected,
            self._view(query, retrieval.window_columns),
            self.db,
            self.matcher,
            self.config,
            self.refiner,
            timings,
            trace,
            self.gate,
            self.map_features,
        )
        result = self.check_prior(result, prior)
        timings["total"] = _elapsed_ms(start)
        result.timings_ms = {k: round(v, 2) for k, v in timings.items()}
        if prior is not None and prior.tracking:
            result.mode = "tracking"
        return result, retrieval, trace

    def tracking_prior(self, prior: PosePrior | None) -> PosePrior | None:
        """``prior`` with its pose guess's heading (about the map's up) when it has none of its own."""
        if prior is None or prior.pose is None:
            return prior
        pose = np.asarray(prior.pose, np.float64)
        problem = rigid_pose_problem(pose)
        if problem is not None:
            raise LidarRelocError(f"the guess T_map_camera {problem}", source="prior.pose")
        if prior.heading_deg is not None:
            return prior
        return replace(prior, heading_deg=float(headings_about_up_deg(pose[:3, 2], self.up)))

    def _tracking_retrieval(self, query, prior: PosePrior, features: Features):
        geometry = geometry_for_camera(
            query.camera_scaled, self.db.face_px, self.db.hec, self.retriever.config
        )
        candidates = tracking_candidates(
            self.retriever.positions,
            self.retriever.window_headings(geometry),
            prior,
            self.config.tracking_views,
        )
        return RetrievalResult(candidates, candidates, geometry, features)
