"""Types shared across the layers: the pose prior, retrieved candidates and the relocalization result."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import numpy as np


class Status(str, Enum):
    localized = "localized"
    not_localized = "not_localized"


class Reason(str, Enum):
    no_candidate = "no_candidate"
    too_few_matches = "too_few_matches"
    pnp_failed = "pnp_failed"
    too_few_inliers = "too_few_inliers"
    # render-to-query: the last rounds' poses disagree (render_to_query.py)
    not_converged = "not_converged"
    # the pose contradicts the request's pose prior (pipeline.pose_within_prior)
    outside_prior = "outside_prior"
    # a view far from the pose explains the query better alone (pipeline.view_rivalry)
    ambiguous = "ambiguous"
    # below the model's calibrated gate (app/localization/gate.py)
    low_confidence = "low_confidence"


@dataclass(frozen=True)
class PosePrior:
    """Restricts retrieval to panoramas within radius_m of position (map frame), optionally to a heading."""

    position: np.ndarray
    radius_m: float
    # The optical axis' heading ± tolerance: degrees counter-clockwise about the map's up axis (mean z axis
    # of the mapping LiDAR poses) from its projected +x axis (app.geometry.headings_about_up_deg).
    heading_deg: float | None = None
    heading_tolerance_deg: float = 45.0
    # A guess of T_map_camera (4x4), e.g. the last answer of a robot that streams: the query is tracked
    # (app/localization/tracking.py: no global retrieval) instead of searched for.
    pose: np.ndarray | None = None

    @property
    def tracking(self) -> bool:
        return self.pose is not None


@dataclass(frozen=True)
class Candidate:
    """A retrieved panorama: id, similarity score, projection position and best window/face."""

    panorama_id: int
    score: float
    position: np.ndarray
    window: int = 0
    # The heading vote's camera heading in the panorama frame (deg from +x towards +y); None: not voted.
    heading_deg: float | None = None


@dataclass
class RelocalizationResult:
    """T_map_camera maps camera coordinates (x right, y down, z forward) into the map frame."""

    status: Status
    reason: Reason | None = None
    T_map_camera: np.ndarray | None = None
    inliers: int = 0
    n_correspondences: int = 0
    inlier_ratio: float = 0.0
    reprojection_error_px: float | None = None  # median over inliers
    covariance: np.ndarray | None = None  # 6x6, ROS order (x, y, z, rot x, rot y, rot z)
    # P(within 3 m / 5 deg) from the model's calibrated gate; None without one
    confidence: float | None = None
    candidates: list[Candidate] = field(default_factory=list)
    timings_ms: dict[str, float] = field(default_factory=dict)
    mode: str = "global"  # "tracking" when the prior carried a pose guess (no global retrieval)
    # Multi-frame answers: the joint inliers of each frame (the first is this image's); None for one frame.
    frame_inliers: tuple[int, ...] | None = None

    @property
    def localized(self) -> bool:
        return self.status is Status.localized
