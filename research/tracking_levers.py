"""Tracking levers toward issue 15's 150 ms (the product keeps the two-window tracking path):

    python -m research.tracking_levers ../shared/data/kitti-odom04 --strategy render [--render-scale 0.5]

``evaluate --prior-radius 10 --track --track-from-truth`` with the tracking queries answered by a strategy:
- ``render``: one perspective render of the map at the pose guess (the query's intrinsics, scaled by
  --render-scale) instead of the two nearest panorama windows, matched in two stages as usual;
- ``render-crop``: that render, one matching stage on a crop where the previous answer's inliers project at
  the guess (both images cut at the same box; two stages when fewer than 20 project);
- ``carry``: the previous answer's inliers carried to this image by camera-to-camera matching (mutual
  nearest XFeat descriptors at half resolution; an inlier takes the descriptor of a keypoint within 3 px),
  PnP on them alone; the usual tracking path when that gives fewer than 60 inliers;
- ``relay``: the map rendered at the previous answer's pose (half the query's resolution) lifts every
  XFeat keypoint of the previous camera image to a map point, not only its inliers; this image is matched
  to that one camera to camera (mutual nearest descriptors) and PnP solves on the lifted points; the usual
  tracking path when that gives fewer than 60 inliers. The render for the next frame is part of each
  answer's time. Errors of one answer carry into the next (no cross-modal match re-anchors a relayed one).
Prints each query's line, then one JSON object (RR, track summary) on the last line.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated

import cv2
import numpy as np
import typer
from scipy.spatial import cKDTree

import app.localization.pipeline as pipeline
from app.evaluation import EvaluationOptions, default_cache_dir, evaluate_kitti
from app.features.base import Features
from app.io.types import scale_camera
from app.localization.lifting import lift_to_3d
from app.localization.matching import Box, Matches, MatchImage, bounding_box, make_crop, match_crops
from app.localization.pipeline import FineTrace, Relocalizer, fine_localize, gate_decision, gather
from app.localization.pnp import estimate_pose
from app.retrieval.query import preprocess_query
from app.types import Candidate, RelocalizationResult, Status
from research.render_view import PerspectiveRenderView

STRATEGIES = ("render", "render-crop", "carry", "relay")
RELAY_SCALE, RELAY_LIFT_PX = 0.5, 1.5
CARRY_SCALE, CARRY_SNAP_PX, CARRY_MIN_SIMILARITY, CARRY_MIN_INLIERS = 0.5, 3.0, 0.8, 60
CROP_MIN_POINTS = 20


def _inlier_positions(trace: FineTrace) -> tuple[np.ndarray, np.ndarray] | None:
    """(query pixels, map positions) of the last PnP's inliers, or None."""
    if not trace.rounds or not trace.pnp:
        return None
    solved = gather(trace.rounds[-1])
    if len(solved) != len(trace.pnp[-1].inlier_mask):
        return None
    mask = trace.pnp[-1].inlier_mask
    return solved.query_xy[mask], solved.positions[mask]


def _project(T_map_camera: np.ndarray, points: np.ndarray, camera) -> np.ndarray:
    T = np.linalg.inv(T_map_camera)
    local = points @ T[:3, :3].T + T[:3, 3]
    local = local[local[:, 2] > 0.5]
    uv = np.column_stack(
        [camera.fx * local[:, 0] / local[:, 2] + camera.cx, camera.fy * local[:, 1] / local[:, 2] + camera.cy]
    )
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < camera.width) & (uv[:, 1] >= 0) & (uv[:, 1] < camera.height)
    return uv[inside]


class LeverRelocalizer(Relocalizer):
    strategy = "render"
    render_scale = 0.5
    carried_inliers: list[int] = []  # carry, relay: inliers of each carried solve, kept or not
    relayed_points: list[int] = []  # relay: keypoints the render lifted, per relayed frame

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.previous: tuple[np.ndarray, np.ndarray] | None = None  # last answer's (pixels, positions)
        self.carried: tuple[np.ndarray, np.ndarray] | None = None  # (descriptors, positions) to carry

    def relocalize_detailed(self, image, camera, prior=None, top_k=None, top_k_prime=None):
        prior = self.tracking_prior(prior)
        tracking = prior is not None and prior.tracking
        if tracking and self.strategy in ("carry", "relay") and self.carried is not None:
            answer = self._carry(image, camera, prior)
            if answer is not None:
                return answer, None, FineTrace()
        if tracking and self.strategy in ("render", "render-crop"):
            result, trace = self._render(image, camera, prior)
            retrieval = None
        else:
            result, retrieval, trace = super().relocalize_detailed(image, camera, prior, top_k, top_k_prime)
        self.previous = _inlier_positions(trace) if result.localized else None
        self.carried = None
        if self.strategy == "carry" and self.previous is not None:
            self.carried = self._carry_state(image, camera, *self.previous)
        if self.strategy == "relay" and result.localized:
            self.carried = self._relay_state(self._carry_features(image, camera), camera, result.T_map_camera)
        return result, retrieval, trace

    # ---- render strategies ----------------------------------------------------------------------------
    def _render(self, image, camera, prior):
        start, timings = time.perf_counter(), {}
        query = preprocess_query(image, camera, face_px=self.db.face_px, hec=self.db.hec)
        features = self.matcher.extract(query.gray, self.config.max_keypoints)
        match_image = MatchImage(
            query.original_gray, query.gray, self._matchable(features, query.camera_scaled)
        )
        scale = self.render_scale
        render_camera = scale_camera(camera, scale, round(camera.width * scale), round(camera.height * scale))
        view = PerspectiveRenderView(
            self.db.projector(),
            render_camera,
            query.scale / scale,
            self.db.panorama_poses,
            None,
            self.db.face_px,
            self.db.hec,
        )
        guess = np.asarray(prior.pose, np.float64)
        rendered = view.at_pose(guess)

        class AtGuess:
            def for_candidate(self, _candidate):
                return rendered

        box = None
        if self.strategy == "render-crop" and self.previous is not None:
            projected = _project(guess, self.previous[1], camera)
            if len(projected) >= CROP_MIN_POINTS:
                box = bounding_box(
                    projected,
                    camera.width,
                    camera.height,
                    self.config.crop_margin_frac,
                    self.config.crop_margin_px / query.scale,
                )
        trace = FineTrace()
        original = pipeline.two_stage_match
        if box is not None:
            pipeline.two_stage_match = lambda backend, q, v, config: _crop_match(
                backend, q, v, config, box, scale
            )
        try:
            candidate = Candidate(panorama_id=0, score=1.0, position=guess[:3, 3].copy())
            result = fine_localize(
                match_image,
                camera,
                [candidate],
                AtGuess(),
                self.db,
                self.matcher,
                self.config,
                None,
                timings,
                trace,
                self.gate,
            )
        finally:
            pipeline.two_stage_match = original
        result = self.check_prior(result, prior)
        timings["total"] = (time.perf_counter() - start) * 1e3
        result.timings_ms = {k: round(v, 1) for k, v in timings.items()}
        result.mode = "tracking"
        return result, trace

    # ---- carry ----------------------------------------------------------------------------------------
    def _carry_features(self, image, camera) -> Features:
        gray = preprocess_query(image, camera, face_px=self.db.face_px, hec=self.db.hec).original_gray
        small = cv2.resize(gray, None, fx=CARRY_SCALE, fy=CARRY_SCALE, interpolation=cv2.INTER_AREA)
        features = self.matcher.extract(small, 2048)
        keypoints = (features.keypoints + 0.5) / CARRY_SCALE - 0.5
        return Features(keypoints.astype(np.float32), features.scores, features.descriptors)

    def _carry_state(self, image, camera, pixels, positions):
        features = self._carry_features(image, camera)
        distance, nearest = cKDTree(features.keypoints).query(pixels)
        close = np.flatnonzero(distance <= CARRY_SNAP_PX)
        _, first = np.unique(nearest[close], return_index=True)
        keep = close[first]
        return features.descriptors[nearest[keep]], positions[keep]

    def _relay_state(self, features: Features, camera, T_map_camera: np.ndarray):
        """(descriptors, map positions) of the keypoints the map rendered at T_map_camera lifts."""
        width, height = round(camera.width * RELAY_SCALE), round(camera.height * RELAY_SCALE)
        render = self.db.projector().render_perspective(
            T_map_camera, scale_camera(camera, RELAY_SCALE, width, height)
        )
        small = (features.keypoints.astype(np.float64) + 0.5) * RELAY_SCALE - 0.5
        ids = lift_to_3d(small, render.point_index, RELAY_LIFT_PX)
        keep = np.flatnonzero(ids >= 0)
        LeverRelocalizer.relayed_points.append(len(keep))
        return features.descriptors[keep], np.asarray(self.db.points_xyz.take(ids[keep]), np.float64)

    def _carry(self, image, camera, prior) -> RelocalizationResult | None:
        start = time.perf_counter()
        features = self._carry_features(image, camera)
        descriptors, positions = self.carried
        similarity = descriptors @ features.descriptors.T
        best, back = similarity.argmax(1), similarity.argmax(0)
        rows = np.arange(len(best))
        matched = np.flatnonzero((back[best] == rows) & (similarity[rows, best] >= CARRY_MIN_SIMILARITY))
        if len(matched) < 6:
            return None
        pixels, points = features.keypoints[best[matched]].astype(np.float64), positions[matched]
        pnp = estimate_pose(pixels, points, camera, self.config)
        LeverRelocalizer.carried_inliers.append(pnp.n_inliers if pnp.success else 0)
        refused, confidence = gate_decision(
            pnp.n_inliers, pnp.inlier_ratio, len(matched), self.config, self.gate
        )
        if not pnp.success or pnp.n_inliers < CARRY_MIN_INLIERS or refused is not None:
            return None
        result = RelocalizationResult(
            status=Status.localized,
            T_map_camera=pnp.T_map_camera,
            inliers=pnp.n_inliers,
            n_correspondences=len(matched),
            inlier_ratio=pnp.inlier_ratio,
            reprojection_error_px=pnp.median_inlier_error_px,
            confidence=confidence,
        )
        result = self.check_prior(result, prior)
        if not result.localized:
            return None
        mask = pnp.inlier_mask
        if self.strategy == "relay":
            self.carried = self._relay_state(features, camera, pnp.T_map_camera)
        else:
            self.carried = (features.descriptors[best[matched][mask]], points[mask])
        result.mode = "tracking"
        result.timings_ms = {"total": round((time.perf_counter() - start) * 1e3, 1)}
        return result


def _crop_match(backend, query: MatchImage, view: MatchImage, config, box: Box, scale: float) -> Matches:
    """One matching stage on the same box of the query and of a render at the guess (``scale`` x query)."""
    view_box = Box(
        int(box.x0 * scale),
        int(box.y0 * scale),
        min(view.full.shape[1], int(np.ceil(box.x1 * scale))),
        min(view.full.shape[0], int(np.ceil(box.y1 * scale))),
    )
    zoom = min(1.0, config.crop_max_side_px / max(box.width, box.height))
    return match_crops(
        backend, make_crop(query.full, box, zoom), make_crop(view.full, view_box, zoom / scale), config
    )


def main(
    data: Annotated[Path, typer.Argument(help="A KITTI sequence folder (../shared/data/...).")],
    strategy: Annotated[str, typer.Option(help=f"One of {STRATEGIES}.")] = "render",
    render_scale: Annotated[float, typer.Option(help="Render size relative to the query camera.")] = 0.5,
    map_frames: str = "0:51:2",
    query_frames: str = "1:51:2",
) -> None:
    if strategy not in STRATEGIES:
        raise typer.BadParameter(f"--strategy must be one of {STRATEGIES}")
    LeverRelocalizer.strategy, LeverRelocalizer.render_scale = strategy, render_scale
    options = EvaluationOptions(
        map_frames=map_frames,
        query_frames=query_frames,
        camera=2,
        prior_radius_m=10.0,
        track=True,
        track_from_truth=True,
        cache_dir=default_cache_dir(),
    )
    report = evaluate_kitti(data, options, make_relocalizer=LeverRelocalizer, log=lambda _line: None)
    for q in report["queries"]:
        print(
            q["frame"],
            q["mode"],
            q["status"],
            q.get("reason"),
            q.get("t_err_m"),
            q.get("r_err_deg"),
            q.get("inliers"),
            q["latency_ms"],
        )
    summary = {"rr": report["rr"], "track": report["track"], "n_localized": report["n_localized"]}
    if strategy in ("carry", "relay"):
        summary["carried_inliers"] = LeverRelocalizer.carried_inliers
    if strategy == "relay":
        summary["relayed_points"] = LeverRelocalizer.relayed_points
    print(json.dumps({"strategy": strategy, "render_scale": render_scale, **summary}))


if __name__ == "__main__":
    typer.run(main)
