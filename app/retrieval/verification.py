"""Geometric verification of retrieval candidates: mutual-NN matches with a panorama's stored keypoints,
lifted through their map points, scored by the inliers of one PnP + RANSAC (a 6-DoF consistency check that
a look-alike facade passes less often than a heading histogram does)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import poselib

from app.geometry import invert_pose, make_pose
from app.io.types import PinholeCamera
from app.retrieval.heading import mutual_nearest_neighbours

MIN_CORRESPONDENCES = 4  # P3P's three, plus one to choose among its solutions


@dataclass(frozen=True)
class Verification:
    inliers: int  # PnP inliers among the mutual-NN matches (0: no pose)
    matches: int  # mutual-NN matches that had a map point
    T_map_camera: np.ndarray | None


def pnp_inliers(
    points_2d: np.ndarray,
    points_3d: np.ndarray,
    camera: PinholeCamera,
    threshold_deg: float,
    max_iterations: int,
) -> tuple[int, np.ndarray | None]:
    """(inliers, T_map_camera) of PoseLib's P3P RANSAC and its Cauchy refinement, the inliers counted at
    the refined pose (as app.localization.pnp counts them; the refined count separated right candidates
    better than RANSAC's own, docs/results.md). The pinhole model without distortion, as heading voting."""
    points_2d = np.asarray(points_2d, np.float64)
    points_3d = np.asarray(points_3d, np.float64)
    camera_dict = {
        "model": "PINHOLE",
        "width": int(camera.width),
        "height": int(camera.height),
        "params": [camera.fx, camera.fy, camera.cx, camera.cy],
    }
    threshold = float(np.sqrt(camera.fx * camera.fy) * np.tan(np.radians(threshold_deg)))
    ransac = {
        "max_reproj_error": threshold,
        "max_iterations": int(max_iterations),
        "min_iterations": min(100, int(max_iterations)),
        "success_prob": 0.9999,
        "seed": 0,
    }
    bundle = {"max_iterations": 100, "loss_type": "CAUCHY", "loss_scale": 0.5 * threshold}
    pose, info = poselib.estimate_absolute_pose(points_2d, points_3d, camera_dict, ransac, bundle)
    if info["num_inliers"] < MIN_CORRESPONDENCES:
        return 0, None
    in_camera = points_3d @ np.asarray(pose.R).T + np.asarray(pose.t)
    depth = in_camera[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        pixels = in_camera[:, :2] / depth[:, None] * [camera.fx, camera.fy] + [camera.cx, camera.cy]
        errors = np.where(depth > 0, np.linalg.norm(pixels - points_2d, axis=1), np.inf)
    inliers = int(np.count_nonzero(errors < threshold))
    if inliers < MIN_CORRESPONDENCES:
        return 0, None
    return inliers, invert_pose(make_pose(pose.R, pose.t))


def verify_candidate(
    query_xy: np.ndarray,
    query_descriptors: np.ndarray,
    map_descriptors: np.ndarray,
    map_points: np.ndarray,
    camera: PinholeCamera,
    threshold_deg: float = 0.5,
    max_iterations: int = 1000,
) -> Verification:
    """Match unit query descriptors to unit map descriptors (mutual NN), count the PnP inliers of the
    (pixel, map point) pairs; ``map_points`` (M, 3) is the map point of each map descriptor (NaN: none)."""
    rows, cols = mutual_nearest_neighbours(query_descriptors, map_descriptors)
    have_point = np.all(np.isfinite(map_points[cols]), axis=1) if len(cols) else np.zeros(0, bool)
    rows, cols = rows[have_point], cols[have_point]
    if len(rows) < MIN_CORRESPONDENCES:
        return Verification(0, len(rows), None)
    inliers, T_map_camera = pnp_inliers(
        query_xy[rows], map_points[cols], camera, threshold_deg, max_iterations
    )
    return Verification(inliers, len(rows), T_map_camera)


def promote_verified(
    hits: list[tuple[int, int, float]], inliers: list[int], noise_sigmas: float
) -> list[tuple[int, int, float]]:
    """(panorama, window, score) hits with the first len(inliers) verified: those whose inliers stand out
    of this query's chance level (>= m + noise_sigmas x sqrt(m), m the median over its verified hits) go
    first, by inliers, scored inliers / best; every other hit follows in its old order, scaled below them.

    Why a per-query chance level: where camera and map share few features, every candidate, right or wrong,
    gets a similar handful of chance inliers (counted like Poisson events: spread ~ sqrt of their level),
    and ranking by them would shuffle a good retrieval."""
    counts = np.asarray(inliers, np.float64)
    if len(counts) == 0:
        return list(hits)
    median = float(np.median(counts))
    floor = max(median + noise_sigmas * np.sqrt(max(median, 1.0)), 1.0)
    promoted = sorted((i for i in range(len(counts)) if counts[i] >= floor), key=lambda i: (-counts[i], i))
    if not promoted:
        return list(hits)
    best = counts[promoted[0]]
    lowest = counts[promoted[-1]] / best
    chosen = set(promoted)
    rest = [hits[i] for i in range(len(hits)) if i not in chosen]
    top = max((s for _, _, s in rest), default=1.0)
    scale = lowest / max(top, 1e-9) * 0.999  # below every promoted hit, keeping their ratios
    return [(hits[i][0], hits[i][1], float(counts[i] / best)) for i in promoted] + [
        (p, w, float(s) * scale) for p, w, s in rest
    ]
