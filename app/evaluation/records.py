"""The per-query record of an evaluation run: what one query gave, scored against its true pose."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from app.geometry import pose_error, quaternion_xyzw


def rounded(value, digits: int = 4):
    """A number or vector as rounded Python floats (None stays None)."""
    if value is None:
        return None
    if isinstance(value, (list, tuple, np.ndarray)):
        return [round(float(v), digits) for v in value]
    return round(float(value), digits)


@dataclass(frozen=True)
class ScoredAnswer:
    """A RelocalizationResult scored against the true T_map_camera."""

    status: str
    mode: str = "global"
    reason: str | None = None
    inliers: int = 0
    n_correspondences: int = 0
    inlier_ratio: float | None = None
    confidence: float | None = None
    reprojection_error_px: float | None = None
    candidates: list[int] = field(default_factory=list)
    timings_ms: dict[str, float] = field(default_factory=dict)
    t_err_m: float | None = None  # None where not localized
    r_err_deg: float | None = None
    est_position: list[float] | None = None
    est_orientation_xyzw: list[float] | None = None  # camera -> map, as the service answers it
    frame_inliers: list[int] | None = None  # multi-frame answers: joint inliers per frame


def score_result(result, truth: np.ndarray) -> ScoredAnswer:
    """Score a RelocalizationResult against the true T_map_camera."""
    errors = {}
    if result.localized and result.T_map_camera is not None:
        t_err, r_err = pose_error(result.T_map_camera, truth)
        errors = {
            "t_err_m": rounded(t_err),
            "r_err_deg": rounded(r_err),
            "est_position": rounded(result.T_map_camera[:3, 3]),
            "est_orientation_xyzw": rounded(quaternion_xyzw(result.T_map_camera), 6),
        }
    return ScoredAnswer(
        status=result.status.value,
        mode=result.mode,
        reason=result.reason.value if result.reason is not None else None,
        inliers=int(result.inliers),
        n_correspondences=int(result.n_correspondences),
        inlier_ratio=rounded(result.inlier_ratio),
        confidence=rounded(result.confidence),
        reprojection_error_px=rounded(result.reprojection_error_px),
        candidates=[int(c.panorama_id) for c in result.candidates],
        timings_ms={k: round(float(v), 1) for k, v in result.timings_ms.items()},
        frame_inliers=None if result.frame_inliers is None else [int(n) for n in result.frame_inliers],
        **errors,
    )


@dataclass(frozen=True)
class TopCandidate:
    """Retrieval's first candidate and its distance to the true position (all None: nothing retrieved)."""

    panorama: int | None = None
    position: list[float] | None = None
    distance_m: float | None = None

    @classmethod
    def of(cls, ranked, truth_position: np.ndarray) -> TopCandidate:
        if not ranked:
            return cls()
        position = np.asarray(ranked[0].position)
        return cls(
            ranked[0].panorama_id, rounded(position), rounded(np.linalg.norm(position - truth_position))
        )


@dataclass(frozen=True)
class QueryRecord:
    """One query: truth, prior, first correct rank and (unless retrieval only) the scored answer."""

    frame: int
    gt_position: list[float]
    prior_position: list[float] | None
    first_correct_rank: int | None  # 1-based, among the top max(RECALL_KS); None: no candidate < 5 m
    answer: ScoredAnswer | None = None  # None: retrieval only
    latency_ms: float | None = None  # the fine stage's wall time (with its retrieval)
    frames: list[int] | None = None  # multi-frame queries: this frame and the earlier ones used
    top1: TopCandidate | None = None  # None: not recorded (the synthetic demo)
    prior_draws: int | None = None  # the synthetic demo: draws until the prior held a panorama
    # Streamed queries whose ranking was fused with earlier frames' (sequence_fused): its first correct rank
    sequence_fused: bool = False
    sequence_rank: int | None = None

    @property
    def status(self) -> str | None:
        return None if self.answer is None else self.answer.status

    @property
    def localized(self) -> bool:
        return self.status == "localized"

    @property
    def tracked(self) -> bool:
        return self.answer is not None and self.answer.mode == "tracking"

    def to_dict(self) -> dict:
        """The report JSON's per-query object (keys in their historical order)."""
        record: dict = {
            "frame": self.frame,
            "gt_position": self.gt_position,
            "prior_position": self.prior_position,
        }
        if self.prior_draws is not None:
            record["prior_draws"] = self.prior_draws
        if self.latency_ms is not None:
            record["latency_ms"] = self.latency_ms
        if self.frames is not None:
            record["frames"] = self.frames
        if self.answer is not None:
            answer = asdict(self.answer)
            if answer["frame_inliers"] is None:  # a multi-frame answer's key only
                del answer["frame_inliers"]
            record.update(answer)
        record["first_correct_rank"] = self.first_correct_rank
        if self.sequence_fused:
            record["sequence_rank"] = self.sequence_rank
        if self.top1 is not None:
            record.update(
                top1_panorama=self.top1.panorama,
                top1_position=self.top1.position,
                top1_distance_m=self.top1.distance_m,
            )
        return record
