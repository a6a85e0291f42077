"""Render-to-query from a given start pose: render the map with the query's intrinsics, match, PnP, re-render
at the new estimate, until the pose stops moving.

The pipeline (app.localization.pipeline.fine_localize with ``map_view="render"``) starts the iteration at a
retrieved candidate's panorama; :func:`render_to_query` starts it at any pose — a pose prior that carries an
orientation (odometry, the previous fix), or, in benchmarks and tests, a perturbed ground truth — and reuses
the same fine stage (two-stage matching, lifting, covisibility filter, PnP, localized/not-localized rules),
so what is measured here is what the pipeline runs.

:class:`QueryRenderView` is a MapView (app.localization.views protocol) that renders the map at a pose with
the query camera, optionally at a reduced ``render_scale`` (the matcher's working resolution: fewer pixels
to fill, several points averaged per pixel, so less LiDAR speckle; its pixel coordinates and point index
stay consistent because the render is made with the scaled intrinsics).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from app.config import DenseRefineConfig, LocalizationConfig, RenderToQueryConfig
from app.errors import LidarRelocError
from app.features.base import FeatureBackend
from app.io.types import PinholeCamera
from app.localization.matching import MatchImage
from app.localization.pipeline import FineTrace, MapPoints, fine_localize
from app.localization.types import Candidate, RelocalizationResult
from app.localization.views import Refiner, Renderer, ViewImage
from app.retrieval.query import scale_camera


class QueryRenderView:
    """Renders the map as the query camera sees it at a pose; ``for_candidate`` renders at ``start_pose``.

    working_scale: the query's working / full-resolution ratio (stage-1 matching runs there);
    render_scale: the render's resolution relative to the query's full resolution (1: full).
    """

    name = "query_render"

    def __init__(self, renderer: Renderer, camera: PinholeCamera, working_scale: float,
                 start_pose: np.ndarray | None = None, render_scale: float = 1.0) -> None:
        self.renderer = renderer
        self.working_scale = float(working_scale)
        self.render_scale = float(render_scale)
        width = max(8, round(camera.width * self.render_scale))
        height = max(8, round(camera.height * self.render_scale))
        self.render_camera = scale_camera(camera, width / camera.width, width, height)
        self.start_pose = None if start_pose is None else np.asarray(start_pose, np.float64)

    def for_candidate(self, candidate: Candidate) -> ViewImage | None:
        if self.start_pose is None:
            return None
        return self.at_pose(self.start_pose)

    def at_pose(self, T_map_camera: np.ndarray) -> ViewImage:
        render = self.renderer.render_perspective(T_map_camera, self.render_camera)
        # Matching coordinates are render pixels: the working image is the render resized by working/render.
        return ViewImage(render.image, render.point_index, self.working_scale / self.render_scale,
                         label=f"render at pose (scale {self.render_scale:g})")


def render_to_query(query: MatchImage, camera: PinholeCamera, T_start: np.ndarray, renderer: Renderer,
                    points: MapPoints, matcher: FeatureBackend, config: LocalizationConfig | None = None,
                    rounds: int = 4, render_scale: float = 1.0, refiner: Refiner | None = None,
                    timings: dict[str, float] | None = None,
                    trace: FineTrace | None = None) -> RelocalizationResult:
    """Localize ``query`` by iterating render -> match -> PnP from ``T_start`` for at most ``rounds`` rounds.

    The loop (inside fine_localize) stops early when the pose moves < 1 cm / 0.05 deg, and keeps the last
    pose that passed the localized thresholds when a later round fails. ``trace`` records each round's
    matches and PnP results (round 0 is the render at ``T_start``).
    """
    config = replace(config or LocalizationConfig(), render_rounds=max(1, int(rounds)))
    if query.features is None:  # extracted once, matched against every round's render
        query = MatchImage(query.full, query.working, matcher.extract(query.working, config.max_keypoints))
    working_scale = float(query.scale_xy.mean())
    view = QueryRenderView(renderer, camera, working_scale, T_start, render_scale)
    start = Candidate(panorama_id=-1, score=1.0, position=np.asarray(T_start, np.float64)[:3, 3].copy())
    return fine_localize(query, camera, [start], view, points, matcher, config, refiner, timings, trace)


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

    def __init__(self, renderer: Renderer, points: MapPoints, matcher: FeatureBackend,
                 config: RenderToQueryConfig | None = None,
                 localization: LocalizationConfig | None = None) -> None:
        self.renderer = renderer
        self.points = points
        self.matcher = matcher
        self.config = config or RenderToQueryConfig()
        c = self.config
        self.localization = replace(localization or LocalizationConfig(), max_keypoints=c.max_keypoints,
                                    crop_max_keypoints=c.max_keypoints, two_stage=c.two_stage,
                                    ransac_threshold_deg=c.ransac_threshold_deg)
        self.last_result: RelocalizationResult | None = None  # diagnostics (meaningless under concurrent calls)

    def refine(self, T_map_camera: np.ndarray, query_gray: np.ndarray, camera: PinholeCamera,
               view: object | None = None) -> np.ndarray | None:
        query = MatchImage.at_scale(query_gray, self.config.working_scale)
        result = render_to_query(query, camera, T_map_camera, self.renderer, self.points, self.matcher,
                                 self.localization, self.config.rounds, self.config.render_scale)
        self.last_result = result
        return result.T_map_camera if result.localized else None


class ChainedRefiner:
    """Several refiners in a row (e.g. render-to-query, then dense NMI); each starts from the last accepted
    pose. Returns None when none of them moved the pose."""

    def __init__(self, refiners: list[Refiner]) -> None:
        self.refiners = list(refiners)
        self.name = "+".join(r.name for r in self.refiners)

    def refine(self, T_map_camera: np.ndarray, query_gray: np.ndarray, camera: PinholeCamera,
               view: object | None = None) -> np.ndarray | None:
        pose, changed = T_map_camera, False
        for refiner in self.refiners:
            refined = refiner.refine(pose, query_gray, camera, view)
            if refined is not None:
                pose, changed = refined, True
        return pose if changed else None


REFINERS = ("none", "render", "dense", "render+dense")


def make_refiner(name: str, db, matcher: FeatureBackend, localization: LocalizationConfig | None = None,
                 render_config: RenderToQueryConfig | None = None,
                 dense_config: DenseRefineConfig | None = None) -> Refiner | None:
    """The final step by name: "none", "render" (render-to-query), "dense" (NMI) or "render+dense".

    db: a MapDatabase (its projector renders; its points and covisibility feed the fine stage).
    """
    if name not in REFINERS:
        raise LidarRelocError(f"unknown refiner {name!r}, expected one of {', '.join(REFINERS)}", source="refine")
    steps: list[Refiner] = []
    if "render" in name:
        steps.append(RenderToQueryRefiner(db.projector(), db, matcher, render_config, localization))
    if "dense" in name:
        from app.localization.dense import DenseNMIRefiner

        steps.append(DenseNMIRefiner(db.projector(), dense_config))
    if not steps:
        return None
    return steps[0] if len(steps) == 1 else ChainedRefiner(steps)
