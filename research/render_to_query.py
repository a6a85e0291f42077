"""Render-to-query from a given start pose: render the map with the query's intrinsics, match, PnP, re-render
at the new estimate, until the pose stops moving.

research.render_view.localize_in_rounds starts the iteration at a retrieved candidate's panorama;
:func:`render_to_query` starts it at any pose — a pose prior that carries an
orientation (odometry, the previous fix), or, in benchmarks and tests, a perturbed ground truth — and reuses
the same fine stage (two-stage matching, lifting, covisibility filter, PnP, localized/not-localized rules),
so what is measured here is what the pipeline runs.

:class:`QueryRenderView` is a MapView (app.localization.views protocol) that renders the map at a pose with
the query camera, optionally at a reduced ``render_scale`` (the matcher's working resolution: fewer pixels
to fill, several points averaged per pixel, so less LiDAR speckle; its pixel coordinates and point index
stay consistent because the render is made with the scaled intrinsics).
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from app.config import LocalizationConfig
from app.errors import LidarRelocError
from app.features.base import FeatureBackend
from app.geometry import pose_error
from app.io.types import PinholeCamera, scale_camera
from app.localization.matching import MatchImage
from app.localization.pipeline import FineTrace, MapPoints, Relocalizer
from app.localization.views import Refiner, ViewImage, level_camera_pose
from app.retrieval.query import preprocess_query
from app.types import Candidate, Reason, RelocalizationResult, Status
from research.config import DenseRefineConfig, RenderToQueryConfig
from research.dense import DenseNMIRefiner
from research.render_view import PerspectiveRenderView, Renderer, localize_in_rounds


class QueryRenderView:
    """Renders the map as the query camera sees it at a pose; ``for_candidate`` renders at ``start_pose``.

    working_scale: the query's working / full-resolution ratio (stage-1 matching runs there);
    render_scale: the render's resolution relative to the query's full resolution (1: full).
    """

    name = "query_render"

    def __init__(
        self,
        renderer: Renderer,
        camera: PinholeCamera,
        working_scale: float,
        start_pose: np.ndarray | None = None,
        render_scale: float = 1.0,
    ) -> None:
        self.renderer = renderer
        self.working_scale = float(working_scale)
        self.render_scale = float(render_scale)
        width = max(8, round(camera.width * self.render_scale))
        height = max(8, round(camera.height * self.render_scale))
        self.render_camera = scale_camera(camera, width / camera.width, width, height)
        self.start_pose = None if start_pose is None else np.asarray(start_pose, np.float64)

    def for_candidate(self, candidate: Candidate) -> ViewImage | None:  # noqa: ARG002 (MapView protocol)
        if self.start_pose is None:
            return None
        return self.at_pose(self.start_pose)

    def at_pose(self, T_map_camera: np.ndarray) -> ViewImage:
        render = self.renderer.render_perspective(T_map_camera, self.render_camera)
        # Matching coordinates are render pixels: the working image is the render resized by working/render.
        return ViewImage(
            render.image,
            render.point_index,
            self.working_scale / self.render_scale,
            label=f"render at pose (scale {self.render_scale:g})",
        )


def render_to_query(
    query: MatchImage,
    camera: PinholeCamera,
    T_start: np.ndarray,
    renderer: Renderer,
    points: MapPoints,
    matcher: FeatureBackend,
    config: LocalizationConfig | None = None,
    rounds: int = 4,
    render_scale: float = 1.0,
    refiner: Refiner | None = None,
    timings: dict[str, float] | None = None,
    trace: FineTrace | None = None,
) -> RelocalizationResult:
    """Localize ``query`` by iterating render -> match -> PnP from ``T_start`` for at most ``rounds`` rounds.

    The loop (localize_in_rounds) stops early when the pose moves < 1 cm / 0.05 deg, and keeps the last
    pose that passed the localized thresholds when a later round fails. ``trace`` records each round's
    matches and PnP results (round 0 is the render at ``T_start``).
    """
    config = config or LocalizationConfig()
    if query.features is None:  # extracted once, matched against every round's render
        query = MatchImage(query.full, query.working, matcher.extract(query.working, config.max_keypoints))
    working_scale = float(query.scale_xy.mean())
    view = QueryRenderView(renderer, camera, working_scale, T_start, render_scale)
    start = Candidate(panorama_id=-1, score=1.0, position=np.asarray(T_start, np.float64)[:3, 3].copy())
    return localize_in_rounds(
        query, camera, [start], view, points, matcher, config, max(1, int(rounds)), refiner, timings, trace
    )


class RenderToQueryRefiner:
    """Render-to-query as the pipeline's final step (views.Refiner): from the PnP pose of the panorama stage,
    render -> match -> PnP for up to ``rounds`` rounds at ``working_scale`` (the render has the query's
    geometry, so it can be matched at a finer scale than the panorama faces allow). Returns the new pose only
    when the last round passes the localized thresholds of ``config``; otherwise None (keep the input).

    points: the map's points and covisibility (a MapDatabase); renderer: its projector; localization: the
    fine stage's settings, of which the keypoint budget, two-stage switch and RANSAC threshold are replaced
    by ``config``'s.
    """

    name = "render_to_query"

    def __init__(
        self,
        renderer: Renderer,
        points: MapPoints,
        matcher: FeatureBackend,
        config: RenderToQueryConfig | None = None,
        localization: LocalizationConfig | None = None,
    ) -> None:
        self.renderer = renderer
        self.points = points
        self.matcher = matcher
        self.config = config or RenderToQueryConfig()
        c = self.config
        # Its own working_scale replaces the panorama stage's working resolution and any upsampling of it.
        self.localization = replace(
            localization or LocalizationConfig(),
            max_keypoints=c.max_keypoints,
            crop_max_keypoints=c.max_keypoints,
            two_stage=c.two_stage,
            ransac_threshold_deg=c.ransac_threshold_deg,
            stage1_upsample=1.0,
        )
        self.last_result: RelocalizationResult | None = (
            None  # diagnostics (meaningless under concurrent calls)
        )

    def run(
        self, T_map_camera: np.ndarray, query_gray: np.ndarray, camera: PinholeCamera
    ) -> RelocalizationResult:
        """render_to_query from ``T_map_camera`` with this refiner's settings (full result; no state kept).

        With two or more rounds, a localized result whose last two successful rounds disagree by more than
        (converged_m, converged_deg) becomes not_localized (Reason.not_converged)."""
        query = MatchImage.at_scale(query_gray, self.config.working_scale)
        trace = FineTrace()
        result = render_to_query(
            query,
            camera,
            T_map_camera,
            self.renderer,
            self.points,
            self.matcher,
            self.localization,
            self.config.rounds,
            self.config.render_scale,
            trace=trace,
        )
        if (
            result.localized
            and self.config.rounds >= 2
            and not converged(trace, self.localization, self.config)
        ):
            return RelocalizationResult(
                status=Status.not_localized,
                reason=Reason.not_converged,
                inliers=result.inliers,
                n_correspondences=result.n_correspondences,
                inlier_ratio=result.inlier_ratio,
                reprojection_error_px=result.reprojection_error_px,
                candidates=result.candidates,
                timings_ms=result.timings_ms,
            )
        return result

    def refine(
        self,
        T_map_camera: np.ndarray,
        query_gray: np.ndarray,
        camera: PinholeCamera,
        view: object | None = None,  # noqa: ARG002 (the Refiner protocol's signature)
    ) -> np.ndarray | None:
        result = self.run(T_map_camera, query_gray, camera)
        self.last_result = result
        return result.T_map_camera if result.localized else None


class PolishRefiner(RenderToQueryRefiner):
    """Render-to-query from an accepted pose with a second backend, as a final step: returns its pose only
    when it localizes, converges and lies within (polish_max_move_m, polish_max_move_deg) of the input, else
    None (keep the input). With a per-map adapted XFeat in the pipeline, the bundled XFeat's poses from near
    the truth are the more precise (kitti-odom04: rotation errors 0.2-0.8 deg against 0.5-1.5 deg), but it
    finds too few matches to localize vegetation-lined stretches on its own; a polish that fails changes
    nothing."""

    name = "polish"

    def refine(
        self,
        T_map_camera: np.ndarray,
        query_gray: np.ndarray,
        camera: PinholeCamera,
        view: object | None = None,
    ) -> np.ndarray | None:
        polished = super().refine(T_map_camera, query_gray, camera, view)
        if polished is None:
            return None
        moved_m, moved_deg = pose_error(polished, T_map_camera)
        if moved_m > self.config.polish_max_move_m or moved_deg > self.config.polish_max_move_deg:
            return None
        return polished


def converged(trace: FineTrace, localization: LocalizationConfig, config: RenderToQueryConfig) -> bool:
    """Whether the last two rounds whose PnP passed the localized thresholds agree within the config's
    bounds."""
    passing = [
        p.T_map_camera
        for p in trace.pnp
        if p.success
        and p.n_inliers >= localization.min_inliers
        and p.inlier_ratio >= localization.min_inlier_ratio
    ]
    if len(passing) < 2:
        return False
    moved_m, moved_deg = pose_error(passing[-1], passing[-2])
    return moved_m <= config.converged_m and moved_deg <= config.converged_deg


class ChainedRefiner:
    """Several refiners in a row (e.g. render-to-query, then dense NMI); each starts from the last accepted
    pose. Returns None when none of them moved the pose."""

    def __init__(self, refiners: list[Refiner]) -> None:
        self.refiners = list(refiners)
        self.name = "+".join(r.name for r in self.refiners)

    def refine(
        self,
        T_map_camera: np.ndarray,
        query_gray: np.ndarray,
        camera: PinholeCamera,
        view: object | None = None,
    ) -> np.ndarray | None:
        pose, changed = T_map_camera, False
        for refiner in self.refiners:
            refined = refiner.refine(pose, query_gray, camera, view)
            if refined is not None:
                pose, changed = refined, True
        return pose if changed else None


REFINERS = ("none", "render", "dense", "render+dense")


def make_refiner(
    name: str,
    db,
    matcher: FeatureBackend,
    localization: LocalizationConfig | None = None,
    render_config: RenderToQueryConfig | None = None,
    dense_config: DenseRefineConfig | None = None,
) -> Refiner | None:
    """The final step by name: "none", "render" (render-to-query), "dense" (NMI) or "render+dense".

    db: a MapDatabase (its projector renders; its points and covisibility feed the fine stage).
    """
    if name not in REFINERS:
        raise LidarRelocError(
            f"unknown refiner {name!r}, expected one of {', '.join(REFINERS)}", source="refine"
        )
    steps: list[Refiner] = []
    if "render" in name:
        steps.append(RenderToQueryRefiner(db.projector(), db, matcher, render_config, localization))
    if "dense" in name:
        steps.append(DenseNMIRefiner(db.projector(), dense_config))
    if not steps:
        return None
    return steps[0] if len(steps) == 1 else ChainedRefiner(steps)


class RenderToQueryRelocalizer(Relocalizer):
    """The Relocalizer with render-to-query as its fine stage's second half.

    1. The method's panorama stage (retrieval, two-stage matching against the retrieved windows, PnP).
    2. Render-to-query (``render_config``) from the panorama stage's pose when it localized; otherwise from
       the first candidates' positions turned to the heading that dense NMI prefers and NMI-aligned
       (``heading_sweep``), then from its sub-threshold PnP pose, ``max_starts`` in all;
       the first start that localizes and converges wins. A result is localized only when render-to-query's
       own PnP passes the thresholds and its last rounds agree (it never takes a start pose as an answer);
       when render-to-query from the panorama pose does not localize (too little to match, or no
       convergence), that result is withdrawn (``verify_panorama_pose``; on kitti-odom04 this removed the
       panorama stage's four remaining false positives and no correct pose).
    3. The optional refiner (e.g. DenseNMIRefiner) on the final pose.

    ``render_matcher``: the backend of step 2 (default: the panorama stage's matcher). With a per-map adapted
    model (train-features) for retrieval and the panorama stage, the bundled XFeat here makes step 2 an
    independent check: on kitti-odom04 (10 m prior) the first adapted model (aligned training crops) in both
    stages localized 20 queries, 6 of them wrong; the bundled model in step 2 localized 14, none wrong.
    """

    def __init__(
        self,
        db,
        backend=None,
        config: LocalizationConfig | None = None,
        retrieval_config=None,
        matcher: FeatureBackend | None = None,
        refiner: Refiner | None = None,
        render_config: RenderToQueryConfig | None = None,
        render_matcher: FeatureBackend | None = None,
    ) -> None:
        super().__init__(db, backend, config, retrieval_config, matcher, refiner=None)
        self.final_refiner = refiner
        self.render_refiner = RenderToQueryRefiner(
            db.projector(), db, render_matcher or self.matcher, render_config, self.config
        )
        self.dense = DenseNMIRefiner(db.projector())  # heading sweeps and alignment of fallback starts

    def _fallback_starts(self, gray: np.ndarray, camera: PinholeCamera, retrieval, trace: FineTrace) -> list:
        """Start poses when the panorama stage failed: the first candidates' positions with the heading that
        dense NMI prefers (a global descriptor confuses a street's two directions), NMI-aligned, best score
        first; then the panorama stage's sub-threshold PnP pose; at most ``max_starts``. (Starting from the
        headings retrieval voted instead, NMI-aligned or not, localized 11 of 25 kitti-odom04 queries with a
        10 m prior against 14 for the sweep.)"""
        config = self.render_refiner.config
        placer = PerspectiveRenderView(
            None, camera, 1.0, self.db.panorama_poses, retrieval.window_columns, self.db.face_px, self.db.hec
        )
        scored = []
        for candidate in retrieval.selected[: config.sweep_candidates if config.heading_sweep else 0]:
            # Headings counted from the mapping vehicle's (the panorama's x axis), all around.
            along_track = level_camera_pose(
                self.db.panorama_poses[candidate.panorama_id], np.array([1.0, 0, 0])
            )
            score, pose = self.dense.heading_sweep(along_track, gray, camera, config.heading_sweep)[0]
            scored.append((score, self.dense.align(pose, gray, camera, config.align_budget_s)))
        starts = [pose for _, pose in sorted(scored, key=lambda item: -item[0])]
        if not config.heading_sweep:
            starts = [placer.candidate_pose(c) for c in retrieval.selected]
        # A PnP pose that missed the thresholds is still a start (often a poor one: see heading_sweep).
        starts += [p.T_map_camera for p in trace.pnp[-1:] if p.success]
        return starts[: config.max_starts]

    def relocalize_detailed(
        self, image: np.ndarray, camera: PinholeCamera, prior=None, top_k=None, top_k_prime=None
    ):
        """Relocalizer.relocalize_detailed with steps 2 and 3 of the class docstring; timings gain
        ``render_to_query`` (and ``refine``) in ms."""
        start = time.perf_counter()
        result, retrieval, trace = super().relocalize_detailed(image, camera, prior, top_k, top_k_prime)
        timings = dict(result.timings_ms)
        gray = preprocess_query(image, camera, face_px=self.db.face_px, hec=self.db.hec).original_gray
        tic = time.perf_counter()
        starts = (
            [result.T_map_camera]
            if result.localized
            else self._fallback_starts(gray, camera, retrieval, trace)
        )
        for pose in starts:
            refined = self.render_refiner.run(pose, gray, camera)
            if refined.localized or (result.localized and self.render_refiner.config.verify_panorama_pose):
                # A panorama-stage pose that a render made at it does not reproduce is not trusted either: at
                # the true pose the render matches the camera image (bench_levers: 54-713 matches at truth).
                refined.candidates = result.candidates
                result = refined
                break
        timings["render_to_query"] = (time.perf_counter() - tic) * 1e3
        if self.final_refiner is not None and result.localized:
            tic = time.perf_counter()
            pose = self.final_refiner.refine(result.T_map_camera, gray, camera, None)
            timings["refine"] = (time.perf_counter() - tic) * 1e3
            if pose is not None:
                result.T_map_camera = pose
        result = self.check_prior(result, prior)  # the fallback starts may have solved outside it
        timings["total"] = (time.perf_counter() - start) * 1e3
        result.timings_ms = {k: round(v, 2) for k, v in timings.items()}
        return result, retrieval, trace


def make_relocalizer(
    refine: str,
    db,
    backend: FeatureBackend | str | None = None,
    config: LocalizationConfig | None = None,
    retrieval_config=None,
    render_config: RenderToQueryConfig | None = None,
    dense_config: DenseRefineConfig | None = None,
    render_matcher: FeatureBackend | None = None,
    polish_matcher: FeatureBackend | None = None,
) -> Relocalizer:
    """The Relocalizer for a ``refine`` choice (REFINERS): with "render" a RenderToQueryRelocalizer
    (render-to-query after the panorama stage, and from the candidates when that stage fails;
    ``render_matcher`` matches its renders, default the backend), with "dense" the NMI refiner as the last
    step; ``polish_matcher``, if given, polishes the pose first (PolishRefiner; with any choice)."""
    if refine not in REFINERS:
        raise LidarRelocError(
            f"unknown refiner {refine!r}, expected one of {', '.join(REFINERS)}", source="refine"
        )
    dense = DenseNMIRefiner(db.projector(), dense_config) if "dense" in refine else None
    polish = None
    if polish_matcher is not None:
        polish = PolishRefiner(db.projector(), db, polish_matcher, render_config, config)
    steps = [step for step in (polish, dense) if step is not None]
    final = None if not steps else steps[0] if len(steps) == 1 else ChainedRefiner(steps)
    if "render" in refine:
        return RenderToQueryRelocalizer(
            db,
            backend,
            config,
            retrieval_config,
            refiner=final,
            render_config=render_config,
            render_matcher=render_matcher,
        )
    return Relocalizer(db, backend, config, retrieval_config, refiner=final)
