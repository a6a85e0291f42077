"""Types shared across the layers: the pose prior and the retrieved candidates (retrieval works with
both), and what the relocalization pipeline returns (the service serializes exactly this)."""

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
    not_converged = "not_converged"  # render-to-query: the last rounds' poses disagree (render_to_query.py)
    outside_prior = (
        "outside_prior"  # the pose contradicts the request's pose prior (pipeline.pose_within_prior)
    )
    ambiguous = (
        "ambiguous"  # a view far from the pose explains the query better alone (pipeline.view_rivalry)
    )
    low_confidence = "low_confidence"  # below the model's calibrated gate (app/localization/gate.py)


@dataclass(frozen=True)
class PosePrior:
    """Restricts retrieval to panoramas within radius_m of position (map frame); optional heading of the
    camera's optical axis ± tolerance, in degrees counter-clockwise about the map's up axis (the mean z
    axis of the mapping trajectory's LiDAR poses) from the map's +x axis projected onto the horizontal
    plane: for a z-up map, the xy-plane heading from +x (app.geometry.headings_about_up_deg)."""

    position: np.ndarray
    radius_m: float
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
    """A retrieved panorama: its id, similarity score, projection position, and the best window/face;
    heading_deg: the camera heading that retrieval's heading vote found, in the panorama frame (deg from its
    +x towards +y), None when not voted."""

    panorama_id: int
    score: float
    position: np.ndarray
    window: int = 0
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
    confidence: float | None = (
        None  # P(within 3 m / 5 deg) from the model's calibrated gate; None without one
    )
    candidates: list[Candidate] = field(default_factory=list)
    timings_ms: dict[str, float] = field(default_factory=dict)
    mode: str = "global"  # "tracking" when the prior carried a pose guess (no global retrieval)

    @property
    def localized(self) -> bool:
        return self.status is Status.localized
