"""Multi-frame queries: consecutive images with odometry solve one generalized-camera pose (first frame's)."""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np
import poselib

from app.config import LocalizationConfig
from app.errors import LidarRelocError
from app.geometry import invert_pose, make_pose, rotation_angle_deg
from app.io.types import PinholeCamera
from app.localization.gate import GateModel
from app.localization.matching import Matches
from app.localization.pipeline import (
    Correspondences,
    ViewTrace,
    consistent_with_views,
    gate_decision,
    gather,
)
from app.localization.pnp import (
    MIN_CORRESPONDENCES,
    poselib_options,
    project_points,
    reprojection_errors,
    reprojection_jacobian,
    threshold_px,
    undistort_points,
    validate_camera,
)
from app.localization.views import ViewImage
from app.types import Candidate, PosePrior, Reason, RelocalizationResult, Status


@dataclass(frozen=True)
class QueryFrame:
    """One frame: T_ref_camera is its camera's pose in the first frame's camera frame (odometry).

    ``matched``: the frame's view traces from its own earlier relocalization (what a streaming client's
    cache holds, ``Relocalizer.relocalize_detailed``'s first round); None: retrieved and matched now.
    ``ranked``: that relocalization's own retrieval ranking (later frames fuse with it), if kept.
    ``own_pose``: that relocalization's answer (T_map_camera) when it was localized on its own: as the
    first frame, where the joint RANSAC starts."""

    image: np.ndarray
    camera: PinholeCamera
    T_ref_camera: np.ndarray
    matched: list[ViewTrace] | None = None
    ranked: list[Candidate] | None = None
    own_pose: np.ndarray | None = None


KEPT_FRAME_IMAGE = np.zeros((0, 0), np.uint8)  # a kept frame's image: its matches are reused, it is not read


def join_kept_frames(
    relocalizer,
    this: QueryFrame,
    kept: list[tuple[PinholeCamera, np.ndarray, list[ViewTrace]]],
    prior: PosePrior | None,
    mode: str,
) -> RelocalizationResult:
    """``this`` frame (its own traces and pose) solved with earlier frames' kept matches, each given as
    (camera, T_ref_camera relative to this one, traces): what a streamed query joins (service, drives)."""
    frames = [this] + [QueryFrame(KEPT_FRAME_IMAGE, camera, T, traces) for camera, T, traces in kept]
    return replace(relocalize_frames(relocalizer, frames, prior), mode=mode)


def own_pose(result: RelocalizationResult) -> np.ndarray | None:
    """A single-frame answer's pose when it passed the gate, else None (why: a look-alike pose that did
    not pass would steer the bounded joint RANSAC to itself; docs/results.md)."""
    return result.T_map_camera if result.localized else None


def compact_traces(traces: list[ViewTrace]) -> list[ViewTrace]:
    """What a later joint solve reads of each trace: kept matches, their map points, candidate, viewpoint.

    Why: a cache of streamed frames holds these instead of the window images (~1 MB each)."""
    compact = []
    for trace in traces:
        kept = np.flatnonzero(trace.kept)
        view = ViewImage(
            np.zeros((0, 0), np.uint8),
            np.zeros((0, 0), np.int32),
            trace.view.working_scale,
            label=trace.view.label,
            viewpoint=trace.view.viewpoint,
            window=trace.view.window,
        )
        matches: Matches = trace.matches.subset(kept)
        compact.append(
            ViewTrace(
                view,
                trace.candidate,
                matches,
                trace.point_ids[kept].copy(),
                np.ones(len(kept), bool),
                trace.positions[kept].copy(),
            )
        )
    return compact


@dataclass(frozen=True)
class RigPnPResult:
    """T_map_ref: the first frame's camera in the map; per-frame inlier masks at that pose."""

    success: bool
    T_map_ref: np.ndarray | None
    inlier_masks: list[np.ndarray]
    errors_px: list[np.ndarray]

    @property
    def n_inliers(self) -> int:
        return int(sum(int(mask.sum()) for mask in self.inlier_masks))

    @property
    def n_correspondences(self) -> int:
        return int(sum(len(mask) for mask in self.inlier_masks))

    @property
    def median_inlier_error_px(self) -> float | None:
        errors = (
            np.concatenate([e[m] for e, m in zip(self.errors_px, self.inlier_masks, strict=True)])
            if self.inlier_masks
            else np.zeros(0)
        )
        return float(np.median(errors)) if errors.size else None


def frame_prior(prior: PosePrior | None, T_ref_camera: np.ndarray) -> PosePrior | None:
    """The prior widened by the distance and rotation of T_ref_camera (its map-frame direction is unknown)."""
    if prior is None:
        return None
    distance = float(np.linalg.norm(T_ref_camera[:3, 3]))
    turned = rotation_angle_deg(np.eye(3), T_ref_camera[:3, :3])
    return replace(
        prior,
        radius_m=prior.radius_m + distance,
        heading_tolerance_deg=min(180.0, prior.heading_tolerance_deg + turned),
    )


def estimate_rig_pose(
    correspondences: list[Correspondences],
    cameras: list[PinholeCamera],
    T_ref_cameras: list[np.ndarray],
    config: LocalizationConfig,
    initial_T_map_ref: np.ndarray | None = None,
) -> RigPnPResult:
    """The rig's (first frame's camera) pose from all frames' correspondences: generalized LO-RANSAC + LM;
    with ``config.rig_seeded_iterations`` set, from ``initial_T_map_ref`` (scored first) within that many."""
    ideal = [undistort_points(c.query_xy, cam) for c, cam in zip(correspondences, cameras, strict=True)]
    points = [np.asarray(c.positions, np.float64) for c in correspondences]
    # One angular threshold for the rig, in the pixels of the first camera (all frames share the threshold).
    threshold = threshold_px(cameras[0], config)
    extrinsics = []
    for T_ref_camera in T_ref_cameras:
        T_camera_ref = invert_pose(T_ref_camera)
        pose = poselib.CameraPose()
        pose.R, pose.t = T_camera_ref[:3, :3], T_camera_ref[:3, 3]
        extrinsics.append(pose)
    camera_dicts = [
        {
            "model": "PINHOLE",
            "width": int(c.width),
            "height": int(c.height),
            "params": [c.fx, c.fy, c.cx, c.cy],
        }
        for c in cameras
    ]
    ransac, bundle = poselib_options(config, threshold)
    start = None
    cap = config.rig_seeded_iterations
    if cap is not None and initial_T_map_ref is not None and np.all(np.isfinite(initial_T_map_ref)):
        T_ref_map = invert_pose(np.asarray(initial_T_map_ref, np.float64))
        start = poselib.CameraPose()
        start.R, start.t = T_ref_map[:3, :3], T_ref_map[:3, 3]
        ransac["max_iterations"] = min(ransac["max_iterations"], cap)
        ransac["min_iterations"] = min(ransac["min_iterations"], ransac["max_iterations"])
    failed = RigPnPResult(
        False, None, [np.zeros(len(p), bool) for p in points], [np.full(len(p), np.inf) for p in points]
    )
    if sum(len(p) for p in points) < MIN_CORRESPONDENCES:
        return failed
    pose, info = poselib.estimate_generalized_absolute_pose(
        ideal, points, extrinsics, camera_dicts, ransac, bundle, initial_pose=start
    )
    T_map_ref = invert_pose(make_pose(pose.R, pose.t))
    if info["num_inliers"] < MIN_CORRESPONDENCES or not np.all(np.isfinite(T_map_ref)):
        return failed
    errors = [
        reprojection_errors(T_map_ref @ T, x, X, cam.K)
        for T, x, X, cam in zip(T_ref_cameras, ideal, points, cameras, strict=True)
    ]
    masks = [e < threshold for e in errors]
    return RigPnPResult(sum(int(m.sum()) for m in masks) >= MIN_CORRESPONDENCES, T_map_ref, masks, errors)


def supporting_ratio(rig: RigPnPResult, min_inliers: int) -> float:
    """The best inlier ratio of one frame at the rig pose, among frames that hold an equal share of
    ``min_inliers``: a frame that matched nothing adds only outliers whatever the pose, so the joint ratio of
    a right answer falls with every such frame (docs/results.md, multi-frame queries)."""
    share = min_inliers / max(len(rig.inlier_masks), 1)
    ratios = [float(mask.mean()) for mask in rig.inlier_masks if len(mask) and mask.sum() >= max(share, 1)]
    return max(ratios, default=0.0)


def rig_gate_decision(
    rig: RigPnPResult, config: LocalizationConfig, gate: GateModel | None
) -> tuple[Reason | None, float | None]:
    """The single-frame gate on the joint inliers and the supporting frame's ratio; an answer joining two
    or more frames also needs ``min_joint_inliers`` (off by default: no such floor separated right from
    wrong joint answers on both streets, docs/results.md)."""
    ratio = supporting_ratio(rig, config.min_inliers)
    refused, confidence = gate_decision(rig.n_inliers, ratio, rig.n_correspondences, config, gate)
    joined = sum(1 for mask in rig.inlier_masks if len(mask)) > 1
    if refused is None and joined and rig.n_inliers < config.min_joint_inliers:
        refused = Reason.too_few_inliers
    return refused, confidence


def relocalize_frames(
    relocalizer,
    frames: list[QueryFrame],
    prior: PosePrior | None = None,
    top_k: int | None = None,
    top_k_prime: int | None = None,
) -> RelocalizationResult:
    """The first frame's pose from all frames' correspondences (relocalizer: a pipeline.Relocalizer)."""
    if not frames:
        raise LidarRelocError("a multi-frame query needs at least one frame", source="frames")
    if not np.allclose(frames[0].T_ref_camera, np.eye(4), atol=1e-9):
        raise LidarRelocError(
            "the first frame is the reference: its T_ref_camera must be the identity", source="frames"
        )
    for frame in frames:
        validate_camera(frame.camera)
        if not (frame.T_ref_camera.shape == (4, 4) and np.all(np.isfinite(frame.T_ref_camera))):
            raise LidarRelocError("every frame's relative pose must be a finite 4x4 matrix", source="frames")
    start = time.perf_counter()
    config: LocalizationConfig = relocalizer.config
    if len(frames) == 1 and frames[0].matched is None:
        only = frames[0]
        return relocalizer.relocalize_detailed(only.image, only.camera, prior, top_k, top_k_prime)[0]
    traces: list[list[ViewTrace]] = []
    candidates: list[Candidate] = []
    seed = frames[0].own_pose
    for k, frame in enumerate(frames):
        if frame.matched is not None:
            traces.append(frame.matched)
            candidates.extend(t.candidate for t in frame.matched if t.candidate is not None)
            continue
        result, _, trace = relocalizer.relocalize_detailed(
            frame.image, frame.camera, frame_prior(prior, frame.T_ref_camera), top_k, top_k_prime
        )
        traces.append(trace.rounds[0] if trace.rounds else [])
        candidates.extend(result.candidates)
        if k == 0:
            seed = own_pose(result)
    candidates = unique_candidates(candidates)
    timings = {"frames": round((time.perf_counter() - start) * 1e3, 2)}
    correspondences = [gather(t) for t in traces]
    n = sum(len(c) for c in correspondences)
    base = RelocalizationResult(status=Status.not_localized, n_correspondences=n, candidates=candidates)
    gate = getattr(relocalizer, "gate", None)
    floor = MIN_CORRESPONDENCES if gate is not None and config.gate == "auto" else config.min_inliers
    if n < max(MIN_CORRESPONDENCES, floor):
        return _finish(replace(base, reason=Reason.too_few_matches), timings, start)
    tic = time.perf_counter()
    rig = estimate_rig_pose(
        correspondences, [f.camera for f in frames], [f.T_ref_camera for f in frames], config, seed
    )
    timings["pnp"] = round((time.perf_counter() - tic) * 1e3, 2)
    if not rig.success or rig.T_map_ref is None:
        return _finish(replace(base, reason=Reason.pnp_failed), timings, start)
    scored = replace(
        base,
        inliers=rig.n_inliers,
        inlier_ratio=rig.n_inliers / max(n, 1),
        reprojection_error_px=rig.median_inlier_error_px,
        frame_inliers=tuple(int(mask.sum()) for mask in rig.inlier_masks),
    )
    refused, confidence = rig_gate_decision(rig, config, gate)
    scored = replace(scored, confidence=confidence)
    if refused is not None:
        return _finish(replace(scored, reason=refused), timings, start)
    for frame, frame_traces, mask in zip(frames, traces, rig.inlier_masks, strict=True):
        viewpoints = [t.view.viewpoint for t in frame_traces if t.kept.any() and t.view.viewpoint is not None]
        if mask.any() and not consistent_with_views(rig.T_map_ref @ frame.T_ref_camera, viewpoints, config):
            return _finish(replace(scored, reason=Reason.pnp_failed), timings, start)
    covariance = None
    if config.covariance:
        covariance = pose_covariance_rig(
            rig.T_map_ref,
            correspondences,
            rig.inlier_masks,
            [f.camera for f in frames],
            [f.T_ref_camera for f in frames],
        )
    result = replace(scored, status=Status.localized, T_map_camera=rig.T_map_ref, covariance=covariance)
    return _finish(relocalizer.check_prior(result, prior), timings, start)


def pose_covariance_rig(
    T_map_ref: np.ndarray,
    correspondences: list[Correspondences],
    masks: list[np.ndarray],
    cameras: list[PinholeCamera],
    T_ref_cameras: list[np.ndarray],
) -> np.ndarray | None:
    """First-order 6x6 covariance of T_map_ref (ROS order, as pnp.pose_covariance) from every frame's
    inliers: a perturbation (dt, dθ) of the reference moves frame k's camera by dt + dθ x (R t_ref_k)
    and turns it by dθ."""
    blocks, residuals = [], []
    for c, mask, camera, T_ref_camera in zip(correspondences, masks, cameras, T_ref_cameras, strict=True):
        if not mask.any():
            continue
        T_map_camera = T_map_ref @ T_ref_camera
        ideal, points = undistort_points(c.query_xy[mask], camera), np.asarray(c.positions[mask], np.float64)
        pixels, depth = project_points(T_map_camera, points, camera.K)
        if not np.all(depth > 1e-6):
            return None
        lever = T_map_ref[:3, :3] @ T_ref_camera[:3, 3]
        skew = np.array([[0, -lever[2], lever[1]], [lever[2], 0, -lever[0]], [-lever[1], lever[0], 0]])
        chain = np.eye(6)
        chain[:3, 3:] = -skew
        blocks.append((reprojection_jacobian(T_map_camera, points, camera.K) @ chain).reshape(-1, 6))
        residuals.append((pixels - ideal).ravel())
    if not blocks:
        return None
    jacobian, residual = np.concatenate(blocks), np.concatenate(residuals)
    if len(residual) <= 6:
        return None
    sigma2 = max(float(residual @ residual) / (len(residual) - 6), 1e-12)
    information = jacobian.T @ jacobian
    if not np.all(np.isfinite(information)) or np.linalg.cond(information) > 1e14:
        return None
    covariance = sigma2 * np.linalg.inv(information)
    return 0.5 * (covariance + covariance.T)


def _finish(result: RelocalizationResult, timings: dict[str, float], start: float) -> RelocalizationResult:
    timings["total"] = round((time.perf_counter() - start) * 1e3, 2)
    return replace(result, timings_ms=timings)


def unique_candidates(candidates: list[Candidate]) -> list[Candidate]:
    first: dict[int, Candidate] = {}
    for candidate in candidates:
        first.setdefault(candidate.panorama_id, candidate)
    return list(first.values())
