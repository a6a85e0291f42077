"""A drive over a map localized in order, as a streaming robot's queries are, and its confident answers.

Each image is one streamed multi-frame query: it joins the ``n_frames - 1`` images before it, placed by the
drive's odometry, with the matches kept from their own queries (what the service's stream cache holds), so
every image is matched once. Self-labelled adaptation (app/storage/jobs.py) trains on the answers with many
joint inliers: a LiDAR-only map has no camera poses, but a drive over it has the service's own answers."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np

from app.geometry import invert_pose
from app.io.types import PinholeCamera
from app.localization.multiframe import QueryFrame, compact_traces, join_kept_frames, own_pose
from app.retrieval.sequence import EarlierRanking
from app.types import PosePrior, RelocalizationResult


@dataclass(frozen=True)
class _Earlier:
    traces: list
    ranked: list
    T_odom_camera: np.ndarray


def localize_drive(
    relocalizer,
    images: Sequence[np.ndarray],
    camera: PinholeCamera,
    T_odom_camera: np.ndarray,
    priors: Sequence[PosePrior | None],
    n_frames: int = 5,
    progress: Callable[[float], None] | None = None,
) -> list[RelocalizationResult]:
    """Every image's answer, in drive order (relocalizer: a pipeline.Relocalizer).

    ``T_odom_camera`` (N, 4, 4): each camera's pose in the drive's odometry frame (only relative motion is
    used); ``priors``: one per image (None: a global query)."""
    if not len(images) == len(T_odom_camera) == len(priors):
        raise ValueError("localize_drive needs one odometry pose and one prior (or None) per image")
    results: list[RelocalizationResult] = []
    history: list[_Earlier] = []  # oldest first
    for k, image in enumerate(images):
        T_camera_odom = invert_pose(np.asarray(T_odom_camera[k], np.float64))
        earlier = [(e, T_camera_odom @ e.T_odom_camera) for e in reversed(history)]  # newest first
        rankings = [EarlierRanking(e.ranked, T) for e, T in earlier if e.ranked]
        result, found, trace = relocalizer.relocalize_detailed(image, camera, priors[k], earlier=rankings)
        traces = compact_traces(trace.rounds[0]) if trace.rounds else []
        ranked = found.own_ranking if result.mode != "tracking" else []
        if earlier:
            this = QueryFrame(image, camera, np.eye(4), traces, own_pose=own_pose(result))
            kept = [(camera, T, e.traces) for e, T in earlier]
            result = join_kept_frames(relocalizer, this, kept, priors[k], result.mode)
        results.append(result)
        if n_frames > 1:
            history = (history + [_Earlier(traces, ranked, np.asarray(T_odom_camera[k], np.float64))])[
                -(n_frames - 1) :
            ]
        if progress is not None:
            progress((k + 1) / len(images))
    return results


@dataclass(frozen=True)
class DriveLabels:
    """The drive's answers that are confident enough to train on: image indices and answered poses."""

    indices: tuple[int, ...]
    poses: np.ndarray  # (M, 4, 4) T_map_camera
    inliers: tuple[int, ...]  # 0 for a label carried by odometry
    n_images: int
    min_inliers: int
    # per label: None (its own answer) or the image whose answer the odometry carried to it
    carried_from: tuple[int | None, ...] = ()

    def summary(self) -> dict:
        """What GET /v1/maps/{id} shows of them: which images, where (map frame, mm) and how supported."""
        carried = self.carried_from or (None,) * len(self.indices)
        return {
            "images": self.n_images,
            "labelled": len(self.indices),
            "min_inliers": self.min_inliers,
            "indices": list(self.indices),
            "positions": [[round(float(v), 3) for v in pose[:3, 3]] for pose in self.poses],
            "inliers": list(self.inliers),
            "carried_from": list(carried),
        }


def confident_answers(results: Sequence[RelocalizationResult], min_inliers: int) -> DriveLabels:
    """The localized answers with at least ``min_inliers`` (joint) inliers."""
    kept = [
        (k, r)
        for k, r in enumerate(results)
        if r.localized and r.T_map_camera is not None and (r.inliers or 0) >= min_inliers
    ]
    poses = (
        np.stack([np.asarray(r.T_map_camera, np.float64) for _, r in kept]) if kept else np.zeros((0, 4, 4))
    )
    return DriveLabels(
        tuple(k for k, _ in kept),
        poses,
        tuple(int(r.inliers or 0) for _, r in kept),
        len(results),
        min_inliers,
    )


def carry_by_odometry(labels: DriveLabels, T_odom_camera: np.ndarray, reach_m: float) -> DriveLabels:
    """Labels plus every other image within ``reach_m`` of odometry path from a labelled one: its pose is
    the nearest (along the drive) label's moved by the odometry between them. Why: wheel odometry drifts
    ~1 % of distance, as little as a good answer's error over a few metres, and it reaches images that the
    model cannot localize yet (what training then teaches it)."""
    T_odom_camera = np.asarray(T_odom_camera, np.float64)
    if reach_m <= 0 or not labels.indices:
        return labels
    steps = np.linalg.norm(np.diff(T_odom_camera[:, :3, 3], axis=0), axis=1)
    along = np.concatenate([[0.0], np.cumsum(steps)])  # path length from the first image
    anchors = np.asarray(labels.indices)
    own = zip(labels.indices, labels.poses, labels.inliers, strict=True)
    rows: dict[int, tuple[np.ndarray, int, int | None]] = {k: (pose, n, None) for k, pose, n in own}
    for k in set(range(labels.n_images)) - set(labels.indices):
        distance = np.abs(along[anchors] - along[k])
        if distance.min() <= reach_m:
            nearest = int(anchors[int(np.argmin(distance))])
            T_map_odom = rows[nearest][0] @ invert_pose(T_odom_camera[nearest])
            rows[k] = (T_map_odom @ T_odom_camera[k], 0, nearest)
    order = sorted(rows)
    return replace(
        labels,
        indices=tuple(order),
        poses=np.stack([rows[k][0] for k in order]),
        inliers=tuple(rows[k][1] for k in order),
        carried_from=tuple(rows[k][2] for k in order),
    )
