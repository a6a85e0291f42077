"""Perspective renders of the map as a map view, and the render -> match -> PnP rounds over them.

The render has the query's intrinsics, so no panorama warp separates the two images; each round renders at
the latest PnP pose. The product matches panorama windows once (app.localization.pipeline.fine_localize).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace
from functools import partial
from typing import Protocol

import numpy as np

from app.config import LocalizationConfig
from app.features.base import FeatureBackend
from app.geometry import pose_error
from app.io.types import PinholeCamera
from app.localization.gate import GateModel
from app.localization.matching import MatchImage
from app.localization.pipeline import FineTrace, MapPoints, fine_localize
from app.localization.views import Refiner, ViewImage, level_camera_pose, project_to_camera, window_viewpoint
from app.types import Candidate, Reason, RelocalizationResult

CONVERGED_M, CONVERGED_DEG = 0.01, 0.05  # render rounds stop when the pose moves less than this


class Renderer(Protocol):
    """MapProjector.render_perspective's shape: a Render with image_u8/image, point_index."""

    def render_perspective(self, T_map_camera: np.ndarray, camera: PinholeCamera): ...


class PerspectiveRenderView:
    """Renders the map with the query camera (full resolution; working_scale brings it to the query's
    working resolution). A candidate is rendered from its panorama's origin looking along its window."""

    name = "render"

    def __init__(
        self,
        renderer: Renderer,
        camera: PinholeCamera,
        working_scale: float,
        panorama_poses: np.ndarray,
        window_columns: Callable[[int], tuple[int, int]],
        face_px: int,
        hec: bool = True,
    ) -> None:
        self.renderer = renderer
        self.camera = camera
        self.working_scale = working_scale
        self.panorama_poses = panorama_poses
        self.window_columns = window_columns
        self.face_px = face_px
        self.hec = hec

    def candidate_pose(self, candidate: Candidate) -> np.ndarray:
        """A level camera at the candidate's panorama, facing its voted heading when it has one, else its
        window's centre."""
        if candidate.heading_deg is not None:
            heading = np.radians(candidate.heading_deg)
            direction = np.array([np.cos(heading), np.sin(heading), 0.0])
            return level_camera_pose(self.panorama_poses[candidate.panorama_id], direction)
        x0, width = self.window_columns(candidate.window)
        return window_viewpoint(self.panorama_poses[candidate.panorama_id], x0, width, self.face_px, self.hec)

    def for_candidate(self, candidate: Candidate) -> ViewImage:
        view = self.at_pose(self.candidate_pose(candidate))
        return replace(view, label=f"render at panorama {candidate.panorama_id} window {candidate.window}")

    def at_pose(self, T_map_camera: np.ndarray) -> ViewImage:
        render = self.renderer.render_perspective(T_map_camera, self.camera)
        return ViewImage(
            render.image,
            render.point_index,
            self.working_scale,
            project=partial(project_to_camera, T_map_camera, self.camera),
            label="render at estimate",
            viewpoint=np.asarray(T_map_camera, np.float64),
        )


class _ViewAtPose:
    """A map view that shows ``view.at_pose(T)`` for any candidate (one render per round)."""

    name = "render"

    def __init__(self, view, T_map_camera: np.ndarray) -> None:
        self.view, self.T_map_camera = view, T_map_camera

    def for_candidate(self, candidate: Candidate) -> ViewImage | None:  # noqa: ARG002 (MapView protocol)
        return self.view.at_pose(self.T_map_camera)


def localize_in_rounds(
    query: MatchImage,
    camera: PinholeCamera,
    candidates: list[Candidate],
    view,
    points: MapPoints,
    matcher: FeatureBackend,
    config: LocalizationConfig,
    rounds: int,
    refiner: Refiner | None = None,
    timings: dict[str, float] | None = None,
    trace: FineTrace | None = None,
    gate: GateModel | None = None,
) -> RelocalizationResult:
    """fine_localize over ``candidates``, then up to ``rounds - 1`` more rounds against ``view.at_pose`` at
    the latest PnP pose (also one below the thresholds, as a better place to render from), stopping once a
    passing pose moves < 1 cm / 0.05 deg, or when a round fails after one passed (that pose stands); then
    the optional refiner."""
    timings = {} if timings is None else timings
    trace = FineTrace() if trace is None else trace
    n_pnp = len(trace.pnp)
    result = fine_localize(
        query, camera, candidates, view, points, matcher, config, None, timings, trace, gate
    )
    if result.reason == Reason.ambiguous:
        return result
    pnp = trace.pnp[-1] if len(trace.pnp) > n_pnp else None
    for _ in range(1, rounds):
        if pnp is None or not pnp.success:
            break
        n_rounds, n_pnp = len(trace.rounds), len(trace.pnp)
        start = replace(candidates[0], position=np.asarray(pnp.T_map_camera, np.float64)[:3, 3].copy())
        refined = fine_localize(
            query,
            camera,
            [start],
            _ViewAtPose(view, pnp.T_map_camera),
            points,
            matcher,
            config,
            None,
            timings,
            trace,
            gate,
        )
        if not trace.rounds[n_rounds]:
            del trace.rounds[n_rounds:]  # the view could not render there
            break
        refined = replace(refined, candidates=list(candidates))
        pnp = trace.pnp[-1] if len(trace.pnp) > n_pnp else None
        if not refined.localized:
            if result.localized:
                break  # keep the last pose that passed the thresholds
            result = refined
            continue
        moved = (
            pose_error(refined.T_map_camera, result.T_map_camera) if result.localized else (np.inf, np.inf)
        )
        result = refined
        if moved[0] < CONVERGED_M and moved[1] < CONVERGED_DEG:
            break
    if refiner is not None and result.localized:
        tic = time.perf_counter()
        refined_pose = refiner.refine(result.T_map_camera, query.full, camera, view)
        timings["refine"] = (time.perf_counter() - tic) * 1e3
        if refined_pose is not None:
            result.T_map_camera = refined_pose
    return result
