"""Pydantic models of every request part and response body (shared by the service and app.client)."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Annotated, Literal

import numpy as np
from pydantic import (
    AllowInfNan,
    BaseModel,
    ConfigDict,
    Field,
    FiniteFloat,
    Strict,
    StrictInt,
    StringConstraints,
    field_validator,
    model_validator,
)

from app.config import LocalizationConfig, resolve_config
from app.geometry import quaternion_xyzw, rigid_pose_problem
from app.io.types import PinholeCamera
from app.types import PosePrior, RelocalizationResult

JobStateName = Literal["queued", "running", "succeeded", "failed"]
MapStatusName = Literal["ingesting", "ready", "failed", "damaged"]

# OpenCV distortion vectors come in these lengths (k1 k2 p1 p2 [k3 [k4 k5 k6 [s1..s4 [tx ty]]]]).
DISTORTION_LENGTHS = (0, 4, 5, 8, 12, 14)


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


# A JSON number, never a string or a boolean ("707.0912" is refused); an integer is accepted; finite.
StrictFiniteFloat = Annotated[float, Strict(), AllowInfNan(False)]


class ErrorBody(BaseModel):
    code: str = Field(description="Machine-readable error code, e.g. invalid_camera, map_not_ready.")
    message: str = Field(description="What is wrong, naming the field or file.")


# --- requests (JSON parts of multipart forms) --------------------------------------------------------------
class CameraIn(_Strict):
    """Pinhole intrinsics of the query image; width and height must equal the image's."""

    width: StrictInt = Field(gt=0)
    height: StrictInt = Field(gt=0)
    fx: StrictFiniteFloat = Field(gt=0)
    fy: StrictFiniteFloat = Field(gt=0)
    cx: StrictFiniteFloat
    cy: StrictFiniteFloat
    distortion: list[StrictFiniteFloat] = Field(default_factory=list)

    @field_validator("distortion")
    @classmethod
    def _distortion_length(cls, value: list[float]) -> list[float]:
        if len(value) not in DISTORTION_LENGTHS:
            raise ValueError(f"must have one of {list(DISTORTION_LENGTHS)} coefficients, got {len(value)}")
        return value

    def to_camera(self) -> PinholeCamera:
        return PinholeCamera(
            self.width, self.height, self.fx, self.fy, self.cx, self.cy, tuple(self.distortion)
        )

    @classmethod
    def from_camera(cls, camera: PinholeCamera) -> CameraIn:
        return cls(  # numpy scalars are not int/float: converted here, the model itself is strict
            width=int(camera.width),
            height=int(camera.height),
            fx=float(camera.fx),
            fy=float(camera.fy),
            cx=float(camera.cx),
            cy=float(camera.cy),
            distortion=[float(k) for k in camera.distortion],
        )


class PriorIn(_Strict):
    """Restrict retrieval to panoramas within radius_m of position (map frame), optionally to a heading;
    with pose (a guess of T_map_camera): tracking, no global retrieval."""

    position: list[FiniteFloat] | None = Field(
        None,
        min_length=3,
        max_length=3,
        description="Centre [x, y, z] of the prior region in the map frame (m). Required without pose; with "
        "pose it defaults to the pose's translation.",
    )
    radius_m: FiniteFloat = Field(gt=0, description="Radius of the prior region around position (m).")
    heading_deg: FiniteFloat | None = Field(
        None,
        description="Heading of the camera's optical axis in the map frame: degrees counter-clockwise about "
        "the map's up axis (the mean z axis of the mapping trajectory's LiDAR poses) from the map's +x axis "
        "projected on the horizontal plane (for a z-up map, the xy-plane heading from +x; on a KITTI map, up "
        "is about -y and forward (+z) is +90). Not the panorama-frame heading of "
        "candidates[].heading_deg in answers. null: no heading constraint (with pose: the pose's heading).",
    )
    heading_tolerance_deg: FiniteFloat = Field(
        45.0,
        gt=0,
        le=180,
        description="Half-width (deg) of the accepted heading interval heading_deg +- this, in the same map "
        "frame convention (counter-clockwise about the map's up axis); used only with heading_deg or pose.",
    )
    pose: list[list[FiniteFloat]] | None = Field(
        None,
        description="Tracking: a guess of the camera's 4x4 T_map_camera, row-major (the pose of an earlier "
        "answer, moved by the robot's odometry where it has one). The service skips global retrieval and "
        "matches the map views nearest the guess, facing its heading (mode: tracking in the answer); the "
        "answer must lie within radius_m and heading_tolerance_deg of it (e.g. 3 m / 15 deg), else it is "
        "not localized and the client falls back to a global query (LidarRelocClient's Tracker does).",
    )

    @model_validator(mode="after")
    def _position_or_pose(self) -> PriorIn:
        if self.pose is not None:
            problem = rigid_pose_problem(self.pose if _rectangular(self.pose) else [[0.0]])
            if problem is not None:
                raise ValueError(f"pose {problem}")
            translation = np.asarray(self.pose, np.float64)[:3, 3]
            if self.position is not None and np.linalg.norm(np.asarray(self.position) - translation) > 1e-3:
                raise ValueError(
                    "position and pose disagree: give one, or the pose's translation as position"
                )
        elif self.position is None:
            raise ValueError("position is required without pose")
        return self

    def to_prior(self) -> PosePrior:
        pose = None if self.pose is None else np.asarray(self.pose, dtype=np.float64)
        if self.position is not None:
            position = np.asarray(self.position, dtype=np.float64)
        else:
            assert pose is not None  # the validator requires a position without a pose
            position = pose[:3, 3].copy()
        return PosePrior(position, self.radius_m, self.heading_deg, self.heading_tolerance_deg, pose=pose)


def _rectangular(rows: list[list[float]]) -> bool:
    return len({len(row) for row in rows}) == 1


def json_part_description(model: type[BaseModel], example: str) -> str:
    """Description of a multipart JSON part: the example, then each field of ``model`` with its description.

    Why: multipart parts are strings in OpenAPI, so the model's own schema would not show."""
    fields = "; ".join(
        f"{name}: {field.description.rstrip('.')}"
        for name, field in model.model_fields.items()
        if field.description
    )
    return f"JSON: {example}. {fields}" if fields else f"JSON: {example}"


FrameName = Annotated[str, StringConstraints(min_length=1, max_length=128, pattern=r"^[A-Za-z0-9._:-]+$")]


class EarlierFrameIn(_Strict):
    frame: FrameName = Field(description="The name an earlier request of this stream gave its frame.")
    T_ref_camera: list[list[FiniteFloat]] = Field(
        description="That frame's camera pose in this request's camera frame (4x4, row-major): the robot's "
        "odometry between the two images, inv(T_odom_this) @ T_odom_earlier."
    )

    @model_validator(mode="after")
    def _rigid(self) -> EarlierFrameIn:
        problem = rigid_pose_problem(self.T_ref_camera if _rectangular(self.T_ref_camera) else [[0.0]])
        if problem is not None:
            raise ValueError(f"T_ref_camera of frame {self.frame!r} {problem}")
        return self


class StreamIn(_Strict):
    """Multi-frame queries for robots that stream: name this frame, and the earlier frames to solve with."""

    id: FrameName = Field(
        description="The robot's stream, e.g. its name (frames are kept per map and stream)."
    )
    frame: FrameName = Field(description="This image's name in the stream (later requests refer to it).")
    earlier: list[EarlierFrameIn] = Field(
        default_factory=list,
        max_length=31,
        description="Earlier frames of the stream, with their odometry relative to this one: their matches "
        "(kept by the service from their own requests) and this image's solve one generalized-camera pose "
        "(this camera's). Frames the service no longer holds are listed in the answer's "
        "stream.missing_frames and left out.",
    )

    @model_validator(mode="after")
    def _distinct(self) -> StreamIn:
        names = [self.frame] + [e.frame for e in self.earlier]
        if len(set(names)) != len(names):
            raise ValueError("stream frames must be distinct, and earlier frames must not name this frame")
        return self


class StreamOut(BaseModel):
    id: str
    frame: str
    used_frames: list[str] = Field(description="Frames whose matches solved the pose, this one first.")
    missing_frames: list[str] = Field(
        description="Earlier frames the service did not hold (expired, evicted, or matched by another "
        "replica): left out of the solve."
    )


class RelocalizeOptions(_Strict):
    top_k: int | None = Field(None, ge=1, le=1000, description="Panoramas kept by retrieval (default 50).")
    top_k_prime: int | None = Field(None, ge=1, le=100, description="Candidates matched finely (default 5).")
    return_matches: bool = Field(
        False,
        description="Also return the 2D-2D matches that were lifted to 3D, per "
        "matched panorama window, with the PnP inliers marked (for drawing them).",
    )


class ViewMatchesOut(BaseModel):
    """Query matches with one panorama window that survived lifting and the covisibility filter."""

    panorama_id: int | None
    window: list[int] | None = Field(
        description="[x0, y0, width, height] of the window in its panorama's pixels (x wraps around)."
    )
    query_xy: list[list[float]] = Field(description="Query pixels (input image, full resolution).")
    panorama_xy: list[list[float]] = Field(description="The matched panorama pixels (x modulo its width).")
    inlier: list[bool] = Field(description="Whether the final PnP counted the match among its inliers.")

    @classmethod
    def from_trace(cls, trace, inliers, panorama_width: int) -> ViewMatchesOut:
        kept = np.flatnonzero(trace.kept)
        window = trace.view.window
        map_xy = np.asarray(trace.matches.map_xy[kept], np.float64)
        if window is not None:
            map_xy = np.column_stack(
                [np.mod(map_xy[:, 0] + window[0], panorama_width), map_xy[:, 1] + window[1]]
            )
        return cls(
            panorama_id=None if trace.candidate is None else int(trace.candidate.panorama_id),
            window=None if window is None else list(window),
            query_xy=np.round(trace.matches.query_xy[kept], 2).tolist(),
            panorama_xy=np.round(map_xy, 2).tolist(),
            inlier=[bool(v) for v in inliers[kept]],
        )


class MapSettingsIn(_Strict):
    """Settings of a map that can change after its ingest."""

    localization: dict = Field(
        default_factory=dict,
        description="Fine-stage settings (any field of app.config.LocalizationConfig, e.g. min_match_score, "
        "min_inliers, rival_distance_m), each checked against its range or choices (422 invalid_params "
        "naming the field); replaces the map's previous ones ({}, or leaving localization out, restores the "
        "defaults).",
    )


class AdaptationParamsIn(_Strict):
    """Training settings of an adaptation (app.config.AdaptationConfig; omitted fields keep defaults)."""

    iterations: int | None = Field(None, ge=1, le=50_000, description="Training iterations (default 5000).")
    learning_rate: FiniteFloat | None = Field(None, gt=0, le=0.01)
    keep_weight: FiniteFloat | None = Field(None, ge=0, le=100)
    max_shift: FiniteFloat | None = Field(None, ge=0, le=0.5, description="Camera-crop shift, crop fraction.")
    scales: list[FiniteFloat] | None = Field(None, min_length=1, max_length=6)
    seed: int | None = Field(None, ge=0)
    poses: Literal["map", "odometry"] | None = Field(
        None,
        description='"map" (default): the poses are the cameras\' T_map_camera, the training labels. '
        '"odometry": the poses are a drive\'s odometry (only their relative motion is used), for a map with '
        "no camera poses: the job localizes the images on the map's current model first, each with the "
        "label_frames - 1 images before it, and trains on the answers with label_min_inliers joint inliers "
        "or more (docs/results.md: labels ~0.1 m off gained as much as true poses).",
    )
    label_frames: int | None = Field(None, ge=1, le=10, description="Frames per joint query (default 5).")
    label_min_inliers: int | None = Field(
        None, ge=0, description="Joint inliers an answer needs to become a label (default 150)."
    )
    label_prior_radius_m: FiniteFloat | None = Field(
        None, gt=0, description="Radius of each image's prior around its row of the priors file (default 10)."
    )
    min_labels: int | None = Field(None, ge=1, description="Fewer labels fail the job (default 3).")
    label_odometry_reach_m: FiniteFloat | None = Field(
        None,
        ge=0,
        description="Images within this much odometry path of a label are labelled too, with its pose moved "
        "by the odometry (default 0: off).",
    )

    @field_validator("scales")
    @classmethod
    def _scales_in_range(cls, value: list[float] | None) -> list[float] | None:
        if value is not None and any(not 0.1 <= s <= 2.0 for s in value):
            raise ValueError("every scale must lie in [0.1, 2]")
        return value

    def to_config(self):
        overrides = {
            "iterations": self.iterations,
            "learning_rate": self.learning_rate,
            "keep_weight": self.keep_weight,
            "max_shift_frac": self.max_shift,
            "scales": None if self.scales is None else tuple(self.scales),
            "seed": self.seed,
            "poses": self.poses,
            "label_frames": self.label_frames,
            "label_min_inliers": self.label_min_inliers,
            "label_prior_radius_m": self.label_prior_radius_m,
            "min_labels": self.min_labels,
            "label_odometry_reach_m": self.label_odometry_reach_m,
        }
        chosen = {k: v for k, v in overrides.items() if v is not None}
        return resolve_config(sections={"adaptation": chosen}).adaptation


# --- responses ---------------------------------------------------------------------------------------------
def _utc(value: datetime | None) -> datetime | None:
    """SQLite returns naive datetimes: they were stored as UTC."""
    if value is not None and value.tzinfo is None:
        return value.replace(tzinfo=UTC)
    return value


class MapCreated(BaseModel):
    map_id: str
    job_id: str
    status: MapStatusName = "ingesting"


class AdaptationCreated(BaseModel):
    map_id: str
    job_id: str = Field(description="The adaptation job (kind adapt); poll GET /v1/jobs/{job_id}.")


class JobInfo(BaseModel):
    id: str
    map_id: str
    kind: str
    state: JobStateName
    stage: str | None
    progress: float = Field(ge=0, le=1)
    message: str | None
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None

    @classmethod
    def from_row(cls, row) -> JobInfo:
        return cls(
            id=row.id,
            map_id=row.map_id,
            kind=row.kind,
            state=row.state,
            stage=row.stage,
            progress=row.progress,
            message=row.message,
            created_at=_utc(row.created_at),
            started_at=_utc(row.started_at),
            finished_at=_utc(row.finished_at),
        )


class Extent(BaseModel):
    min: list[float]
    max: list[float]


class MapInfo(BaseModel):
    id: str
    name: str
    status: MapStatusName
    backend: str
    n_points: int | None
    n_panoramas: int | None
    extent: Extent | None
    params: dict
    message: str | None
    created_at: datetime
    ready_at: datetime | None
    job_id: str | None = Field(None, description="The map's latest job (ingest or adaptation).")
    feature_model: dict | None = Field(
        None,
        description="The feature model adapted to this map by an adaptation job (path, manifest_sha256, "
        "iterations, views, adapted_at, ...); null: the bundled model.",
    )

    @classmethod
    def from_row(cls, row, job_id: str | None) -> MapInfo:
        return cls(
            id=row.id,
            name=row.name,
            status=row.status,
            backend=row.backend,
            n_points=row.n_points,
            n_panoramas=row.n_panoramas,
            extent=row.extent,
            params=row.params,
            message=row.message,
            created_at=_utc(row.created_at),
            ready_at=_utc(row.ready_at),
            job_id=job_id,
            feature_model=row.feature_model,
        )


class MapList(BaseModel):
    maps: list[MapInfo]


class Pose(BaseModel):
    frame_id: str = Field(description="The map id: the pose is in that map's frame.")
    position: list[float] = Field(description="Camera centre in the map frame (m).")
    orientation_xyzw: list[float] = Field(description="Rotation camera -> map as a quaternion (x, y, z, w).")
    T_map_camera: list[list[float]] = Field(description="4x4 camera-to-map transform, row-major.")


class CandidateOut(BaseModel):
    panorama_id: int
    score: float = Field(
        description="Retrieval score: the share of query keypoints whose matches voted for "
        "the candidate's heading (heading voting), else the window similarity; tracking: 1 / (1 + the "
        "panorama's distance from the guess in m)"
    )
    position: list[float]
    window: int
    heading_deg: float | None = Field(
        None,
        description="Camera heading retrieval voted for, in the panorama's own frame (x forward, y left, z "
        "up): degrees from the panorama's +x towards its +y. Not the map-frame convention of "
        "prior.heading_deg. null: no heading voting.",
    )


_PATCH = 'PATCH /v1/maps/{map_id} {"localization": {"%s": ...}}'


class Thresholds(BaseModel):
    """The acceptance gate that applied to this answer (the map's LocalizationConfig and calibrated gate)."""

    decided_by: Literal["inlier_thresholds", "calibrated_gate"] = Field(
        description="What accepted or refused the pose: calibrated_gate where gate is auto and the map's "
        "model carries a calibrated gate (gate.json; refusal: low_confidence), else inlier_thresholds "
        "(min_inliers and min_inlier_ratio; refusal: too_few_matches or too_few_inliers)."
    )
    gate: Literal["auto", "thresholds"] = Field(
        description="The map's gate setting: auto (the calibrated gate where the model has one, else the "
        "inlier thresholds) or thresholds (always the inlier thresholds). Changed by " + _PATCH % "gate" + "."
    )
    min_inliers: int = Field(
        description="With inlier_thresholds: the pose needs at least this many PnP inliers "
        "(too_few_inliers), and the query at least this many 2D-3D correspondences (too_few_matches). "
        "Changed by " + _PATCH % "min_inliers" + "."
    )
    min_inlier_ratio: float = Field(
        description="With inlier_thresholds: the pose needs at least this share of its correspondences as "
        "inliers (too_few_inliers). Changed by " + _PATCH % "min_inlier_ratio" + "."
    )
    min_joint_inliers: int = Field(
        0,
        description="A streamed answer that joins two or more frames also needs this many joint inliers "
        "(too_few_inliers; 0: off, the default). Changed by " + _PATCH % "min_joint_inliers" + ".",
    )
    min_confidence: float | None = Field(
        None,
        description="With calibrated_gate: the confidence the pose needs (low_confidence below it): the "
        "map's min_confidence setting, or the gate's calibrated threshold when that is unset; null with "
        "inlier_thresholds (not applied). Changed by " + _PATCH % "min_confidence" + ".",
    )

    @classmethod
    def of(cls, config, gate=None) -> Thresholds:
        """What a relocalizer with this config and gate (GateModel or None) applies (see gate_decision)."""
        calibrated = gate is not None and config.gate == "auto"
        threshold = None
        if calibrated:
            threshold = gate.threshold if config.min_confidence is None else config.min_confidence
        return cls(
            decided_by="calibrated_gate" if calibrated else "inlier_thresholds",
            gate=config.gate,
            min_inliers=int(config.min_inliers),
            min_inlier_ratio=float(config.min_inlier_ratio),
            min_joint_inliers=int(config.min_joint_inliers),
            min_confidence=None if threshold is None else float(threshold),
        )


class RelocalizeResponse(BaseModel):
    map_id: str
    status: Literal["localized", "not_localized"]
    mode: Literal["global", "tracking"] = Field(
        "global",
        description="global: retrieval over the map (within the prior's region); tracking: the prior "
        "carried a pose guess, matched against the map views nearest it (no retrieval).",
    )
    reason: str | None = Field(
        None,
        description="Why not localized: no_candidate (retrieval kept no panorama; tracking: no panorama "
        "within radius_m of the guess), too_few_matches (fewer than 4 2D-3D correspondences or, with "
        "inlier_thresholds, than thresholds.min_inliers), pnp_failed (no pose, or one no matched "
        "view could have seen), too_few_inliers (below thresholds.min_inliers or min_inlier_ratio), "
        "not_converged (render-to-query did not settle; evaluate only), outside_prior (the pose lies outside "
        "the request's prior region or heading), ambiguous (a candidate far from the pose fits the image "
        "better on its own: a look-alike place), low_confidence (below thresholds.min_confidence, the map "
        "model's calibrated gate).",
    )
    pose: Pose | None
    covariance: list[list[float]] | None = Field(
        None, description="6x6 pose covariance, ROS order (x, y, z, rot x, rot y, rot z), or null."
    )
    inliers: int
    n_correspondences: int
    inlier_ratio: float
    confidence: float | None = Field(
        None,
        description="Probability that the pose is within 3 m / 5 deg, from the map model's calibrated "
        "acceptance gate (gate.json of its model folder); null when the model has none.",
    )
    reprojection_error_px: float | None
    thresholds: Thresholds = Field(
        description="The acceptance thresholds that applied to this answer (the map's settings): what a "
        "not_localized answer missed, e.g. inliers 40 against min_inliers 50."
    )
    candidates: list[CandidateOut]
    timings_ms: dict[str, float]
    matches: list[ViewMatchesOut] | None = Field(
        None, description="With options.return_matches: the lifted matches per matched window (else null)."
    )
    stream: StreamOut | None = Field(
        None, description="With a stream part: the frames the answer used (multi-frame queries)."
    )

    @classmethod
    def from_result(
        cls,
        map_id: str,
        result: RelocalizationResult,
        extra_timings: dict[str, float],
        thresholds: Thresholds | None = None,
    ) -> RelocalizeResponse:
        # thresholds: the relocalizer's; default: LocalizationConfig's, without a calibrated gate.
        if thresholds is None:
            thresholds = Thresholds.of(LocalizationConfig())
        pose = None
        if result.T_map_camera is not None:
            T = np.asarray(result.T_map_camera, dtype=np.float64)
            pose = Pose(
                frame_id=map_id,
                position=T[:3, 3].tolist(),
                orientation_xyzw=quaternion_xyzw(T).tolist(),
                T_map_camera=T.tolist(),
            )
        covariance = None if result.covariance is None else np.asarray(result.covariance, float).tolist()
        return cls(
            map_id=map_id,
            status=result.status.value,
            mode=result.mode,
            reason=None if result.reason is None else result.reason.value,
            pose=pose,
            covariance=covariance,
            inliers=int(result.inliers),
            n_correspondences=int(result.n_correspondences),
            inlier_ratio=float(result.inlier_ratio),
            confidence=None if result.confidence is None else float(result.confidence),
            reprojection_error_px=None
            if result.reprojection_error_px is None
            else float(result.reprojection_error_px),
            thresholds=thresholds,
            candidates=[
                CandidateOut(
                    panorama_id=int(c.panorama_id),
                    score=float(c.score),
                    position=np.asarray(c.position, float).tolist(),
                    window=int(c.window),
                    heading_deg=None if c.heading_deg is None else float(c.heading_deg),
                )
                for c in result.candidates
            ],
            timings_ms={**{k: float(v) for k, v in result.timings_ms.items()}, **extra_timings},
        )

    def T_map_camera(self) -> np.ndarray | None:
        return None if self.pose is None else np.asarray(self.pose.T_map_camera, dtype=np.float64)


class PanoramaOut(BaseModel):
    index: int
    position: list[float] = Field(description="Projection centre in the map frame (m).")
    top_view: list[float] = Field(
        description="[u, v]: position on the map's horizontal plane (m, the basis of "
        "PanoramaList.top_view_basis)."
    )


class PanoramaList(BaseModel):
    """Where a map's panoramas are, for drawing the mapping trajectory from above."""

    map_id: str
    up: list[float] = Field(description="The map's up axis (mean z axis of the trajectory's LiDAR poses).")
    top_view_basis: list[list[float]] = Field(
        description="Two horizontal unit axes [e_u, e_v] (map frame): top_view = [p . e_u, p . e_v]; e_u is "
        "the heading-0 direction of prior.heading_deg, e_v heading 90."
    )
    panoramas: list[PanoramaOut]


class Health(BaseModel):
    status: Literal["ok"] = "ok"


class Readiness(BaseModel):
    ready: bool
    checks: dict[str, str] = Field(description="Each check: 'ok' or what is wrong.")
