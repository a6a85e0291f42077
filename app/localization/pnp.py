"""Absolute camera pose from 2D-3D correspondences: RANSAC, then refinement on the inliers.

Solvers (``LocalizationConfig.solver``): PoseLib LO-RANSAC + LM, or OpenCV USAC + solvePnPRefineLM; both
work on undistorted pixels with an angular inlier threshold (docs/decisions.md). An option
(``upright_threshold_deg``, off) first keeps only what a level camera about the views' up explains
(``level_consensus``): fewer chance inliers for a wrong pose at cross-modal inlier ratios.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np
import poselib

from app.config import CHOICES, LocalizationConfig
from app.errors import CameraError, LidarRelocError
from app.geometry import invert_pose, make_pose
from app.io.types import PinholeCamera

SOLVERS = CHOICES["localization"]["solver"]
_OPENCV_FLAGS = {"opencv_magsac": cv2.USAC_MAGSAC, "opencv_accurate": cv2.USAC_ACCURATE}
MIN_CORRESPONDENCES = 4  # P3P needs 3, plus one to disambiguate
MINIMAL_SAMPLE = 3  # P3P's, the minimal sample of both solvers' RANSAC
UPRIGHT_SAMPLE = 2  # PoseLib's up2p: a level camera (heading and position) from two correspondences
UPRIGHT_BATCH = 128  # level hypotheses scored at once


@dataclass(frozen=True)
class PnPResult:
    """T_map_camera (camera -> map; None: no pose); inlier_mask (N,) and reprojection_errors (N,) px (inf
    behind) at the final pose, undistorted; covariance 6x6 in ROS order (x, y, z, rot x, rot y, rot z)."""

    success: bool
    T_map_camera: np.ndarray | None
    inlier_mask: np.ndarray
    reprojection_errors: np.ndarray
    covariance: np.ndarray | None = None
    solver: str = ""

    @property
    def n_inliers(self) -> int:
        return int(self.inlier_mask.sum())

    @property
    def inlier_ratio(self) -> float:
        return self.n_inliers / max(len(self.inlier_mask), 1)

    @property
    def median_inlier_error_px(self) -> float | None:
        if self.n_inliers == 0:
            return None
        return float(np.median(self.reprojection_errors[self.inlier_mask]))


def validate_camera(camera: PinholeCamera) -> None:
    values = np.array([camera.fx, camera.fy, camera.cx, camera.cy], np.float64)
    if not np.all(np.isfinite(values)) or camera.fx <= 0 or camera.fy <= 0:
        raise CameraError(
            f"focal lengths must be finite and positive, got fx={camera.fx}, fy={camera.fy}", source="camera"
        )
    if camera.width <= 0 or camera.height <= 0:
        raise CameraError(f"image size must be positive, got {camera.width}x{camera.height}", source="camera")
    if camera.distortion and not np.all(np.isfinite(np.asarray(camera.distortion, np.float64))):
        raise CameraError(f"distortion coefficients must be finite, got {camera.distortion}", source="camera")
    if len(camera.distortion) not in (0, 4, 5, 8, 12, 14):
        raise CameraError(
            f"OpenCV takes 4, 5, 8, 12 or 14 distortion coefficients, got {len(camera.distortion)}",
            source="camera",
        )


def undistort_points(points_2d: np.ndarray, camera: PinholeCamera) -> np.ndarray:
    """Pixel coordinates of an ideal pinhole camera with the same K (identity when there is no distortion)."""
    points = np.asarray(points_2d, np.float64).reshape(-1, 2)
    if not camera.distortion or not np.any(camera.distortion) or len(points) == 0:
        return points.copy()
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)
    ideal = cv2.undistortPoints(
        points.reshape(-1, 1, 2),
        camera.K,
        np.asarray(camera.distortion, np.float64),
        R=None,
        P=camera.K,
        criteria=criteria,
    )
    return ideal.reshape(-1, 2)


def project_points(
    T_map_camera: np.ndarray, points_3d: np.ndarray, K: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole projection of map points: (pixels (N, 2), depth along the optical axis (N,))."""
    T_camera_map = invert_pose(T_map_camera)
    in_camera = points_3d @ T_camera_map[:3, :3].T + T_camera_map[:3, 3]
    depth = in_camera[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        normalized = in_camera[:, :2] / depth[:, None]
    return normalized @ K[:2, :2].T + K[:2, 2], depth


def reprojection_errors(
    T_map_camera: np.ndarray, points_2d: np.ndarray, points_3d: np.ndarray, K: np.ndarray
) -> np.ndarray:
    """Euclidean reprojection error per correspondence in pixels; inf for points at or behind the camera."""
    pixels, depth = project_points(T_map_camera, points_3d, K)
    errors = np.linalg.norm(pixels - points_2d, axis=1)
    errors[~(depth > 1e-6)] = np.inf
    return errors


def reprojection_jacobian(T_map_camera: np.ndarray, points_3d: np.ndarray, K: np.ndarray) -> np.ndarray:
    """d(pixel)/d(pose) (N, 2, 6) for the perturbation R' = exp([dθ]x) R, t' = t + dt of T_map_camera,
    parameters ordered (dt_x, dt_y, dt_z, dθ_x, dθ_y, dθ_z) in the map frame (ROS covariance order)."""
    rotation, position = T_map_camera[:3, :3], T_map_camera[:3, 3]
    offset = points_3d - position  # v = X - t in the map frame
    in_camera = offset @ rotation  # R^T v
    x, y, z = in_camera.T
    fx, fy = K[0, 0], K[1, 1]
    d_pixel_d_camera = np.zeros((len(points_3d), 2, 3))
    d_pixel_d_camera[:, 0, 0] = fx / z
    d_pixel_d_camera[:, 0, 2] = -fx * x / z**2
    d_pixel_d_camera[:, 1, 1] = fy / z
    d_pixel_d_camera[:, 1, 2] = -fy * y / z**2
    # p_c = R^T exp(-[dθ]x)(v - dt): d p_c/d dt = -R^T, d p_c/d dθ = R^T [v]x
    skew = np.zeros((len(points_3d), 3, 3))
    skew[:, 0, 1], skew[:, 0, 2] = -offset[:, 2], offset[:, 1]
    skew[:, 1, 0], skew[:, 1, 2] = offset[:, 2], -offset[:, 0]
    skew[:, 2, 0], skew[:, 2, 1] = -offset[:, 1], offset[:, 0]
    d_camera_d_pose = np.concatenate(
        [np.broadcast_to(-rotation.T, (len(points_3d), 3, 3)), rotation.T @ skew], axis=2
    )
    return d_pixel_d_camera @ d_camera_d_pose


def pose_covariance(
    T_map_camera: np.ndarray, points_2d: np.ndarray, points_3d: np.ndarray, K: np.ndarray
) -> np.ndarray | None:
    """6x6 sigma^2 (J^T J)^-1 of T_map_camera (ROS order, rotations about map axes); None if degenerate."""
    n = len(points_3d)
    if n < MIN_CORRESPONDENCES:
        return None
    pixels, depth = project_points(T_map_camera, points_3d, K)
    if not np.all(depth > 1e-6):
        return None
    residuals = (pixels - points_2d).ravel()
    sigma2 = max(float(residuals @ residuals) / (2 * n - 6), 1e-12)
    jacobian = reprojection_jacobian(T_map_camera, points_3d, K).reshape(-1, 6)
    information = jacobian.T @ jacobian
    if not np.all(np.isfinite(information)) or np.linalg.cond(information) > 1e14:
        return None
    covariance = sigma2 * np.linalg.inv(information)
    return 0.5 * (covariance + covariance.T)


def iterations_to_find(
    inliers: int, n_correspondences: int, confidence: float, sample: int = MINIMAL_SAMPLE
) -> int:
    """RANSAC iterations that draw one all-inlier minimal sample (of ``sample`` correspondences) from a
    consensus of ``inliers`` out of ``n_correspondences`` with probability ``confidence``: enough to answer
    "is there such a pose?"."""
    fraction = min(max(inliers, 0) / max(n_correspondences, 1), 1.0)
    p_good_sample = fraction**sample
    if p_good_sample >= 1.0:
        return 1
    if p_good_sample <= 0.0 or confidence <= 0.0:
        return np.iinfo(np.int32).max
    return int(np.ceil(np.log1p(-min(confidence, 1.0 - 1e-12)) / np.log1p(-p_good_sample)))


def threshold_px(camera: PinholeCamera, config: LocalizationConfig) -> float:
    return float(np.sqrt(camera.fx * camera.fy) * np.tan(np.radians(config.ransac_threshold_deg)))


def poselib_options(config: LocalizationConfig, threshold: float) -> tuple[dict, dict]:
    """(RANSAC, bundle) options of PoseLib's absolute-pose solvers; one camera's and a rig's share them."""
    ransac = {
        "max_reproj_error": threshold,
        "max_iterations": config.ransac_max_iterations,
        "min_iterations": min(100, config.ransac_max_iterations),
        "success_prob": config.ransac_confidence,
        "seed": 0,
    }
    # PoseLib's own default: Cauchy loss at half the threshold for the final LM on the inliers.
    bundle = {
        "max_iterations": config.refine_iterations,
        "loss_type": "CAUCHY",
        "loss_scale": 0.5 * threshold,
    }
    return ransac, bundle


def _solve_poselib(
    points_2d: np.ndarray,
    points_3d: np.ndarray,
    camera: PinholeCamera,
    config: LocalizationConfig,
    threshold: float,
) -> np.ndarray | None:
    camera_dict = {
        "model": "PINHOLE",
        "width": int(camera.width),
        "height": int(camera.height),
        "params": [camera.fx, camera.fy, camera.cx, camera.cy],
    }
    ransac, bundle = poselib_options(config, threshold)
    pose, info = poselib.estimate_absolute_pose(points_2d, points_3d, camera_dict, ransac, bundle)
    if info["num_inliers"] < MIN_CORRESPONDENCES:
        return None
    return invert_pose(make_pose(pose.R, pose.t))


def _solve_opencv(
    points_2d: np.ndarray,
    points_3d: np.ndarray,
    camera: PinholeCamera,
    config: LocalizationConfig,
    threshold: float,
) -> np.ndarray | None:
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(
        points_3d,
        points_2d,
        camera.K,
        None,
        iterationsCount=config.ransac_max_iterations,
        reprojectionError=threshold,
        confidence=config.ransac_confidence,
        flags=_OPENCV_FLAGS[config.solver],
    )
    if not ok or inliers is None or len(inliers) < MIN_CORRESPONDENCES:
        return None
    inliers = np.asarray(inliers, np.intp).ravel()
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, config.refine_iterations, 1e-10)
    rvec, tvec = cv2.solvePnPRefineLM(
        points_3d[inliers], points_2d[inliers], camera.K, None, rvec, tvec, criteria
    )
    return invert_pose(make_pose(cv2.Rodrigues(rvec)[0], tvec.ravel()))


def upright_world(up: np.ndarray) -> np.ndarray:
    """(3, 3) rotation whose rows are a frame with y = -up: up2p's world (a level camera turns about y)."""
    y = -np.asarray(up, np.float64) / max(float(np.linalg.norm(up)), 1e-12)
    helper = np.array([1.0, 0.0, 0.0]) if abs(y[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    x = np.cross(y, helper)
    x /= np.linalg.norm(x)
    return np.stack([x, y, np.cross(x, y)])


def _count_within(
    rotations: np.ndarray,
    translations: np.ndarray,
    bearings: np.ndarray,
    points: np.ndarray,
    cos_limit: float,
) -> np.ndarray:
    """(H,) correspondences whose bearing is within the angle of cosine ``cos_limit``, per hypothesis."""
    in_camera = rotations.astype(np.float32) @ points.T + translations.astype(np.float32)[:, :, None]
    dots = np.einsum("hin,in->hn", in_camera, bearings.T)
    squares = np.einsum("hin,hin->hn", in_camera, in_camera)
    return np.count_nonzero((dots > 0) & (dots * dots > np.float32(cos_limit**2) * squares), axis=1)


def level_consensus(
    ideal_px: np.ndarray,
    points_3d: np.ndarray,
    camera: PinholeCamera,
    up: np.ndarray,
    config: LocalizationConfig,
) -> np.ndarray:
    """Indices of the correspondences that the best level camera (RANSAC over PoseLib's up2p) explains
    within ``config.upright_threshold_deg``; its stopping rule is the solvers' own, for 2-point samples.

    The threshold is wider than the inlier threshold because a real camera is only nearly level (KITTI's:
    0.6-1.5 deg against its panorama's up); the 6-DoF pose is then solved on these correspondences only."""
    n = len(points_3d)
    bearings = np.c_[ideal_px, np.ones(n)] @ np.linalg.inv(camera.K).T
    bearings /= np.linalg.norm(bearings, axis=1, keepdims=True)
    centre = points_3d.mean(axis=0)
    world = (points_3d - centre) @ upright_world(up).T  # centred: up2p's coordinates stay well scaled
    world32, bearings32 = world.astype(np.float32), bearings.astype(np.float32)
    cos_limit = float(np.cos(np.radians(config.upright_threshold_deg or 0.0)))
    rng = np.random.default_rng(0)
    best_count, best = 0, None
    needed, done = config.ransac_max_iterations, 0
    while done < min(needed, config.ransac_max_iterations):
        first = rng.integers(n, size=UPRIGHT_BATCH)
        second = (first + rng.integers(1, n, size=UPRIGHT_BATCH)) % n  # never the same correspondence
        done += UPRIGHT_BATCH
        pairs = zip(first, second, strict=True)
        poses = [p for i, j in pairs for p in poselib.up2p(bearings[[i, j]], world[[i, j]])]
        if not poses:
            continue
        rotations, translations = np.array([p.R for p in poses]), np.array([p.t for p in poses])
        counts = _count_within(rotations, translations, bearings32, world32, cos_limit)
        k = int(np.argmax(counts))
        if counts[k] > best_count:
            best_count, best = int(counts[k]), (rotations[k], translations[k])
            needed = iterations_to_find(best_count, n, config.ransac_confidence, UPRIGHT_SAMPLE)
    if best is None:
        return np.zeros(0, np.intp)
    in_camera = world @ best[0].T + best[1]
    norms = np.maximum(np.linalg.norm(in_camera, axis=1), 1e-12)
    cosines = np.einsum("ni,ni->n", in_camera, bearings) / norms
    return np.flatnonzero(cosines > cos_limit)


def _failed(n: int, solver: str) -> PnPResult:
    return PnPResult(False, None, np.zeros(n, bool), np.full(n, np.inf), None, solver)


def estimate_pose(
    points_2d: np.ndarray,
    points_3d: np.ndarray,
    camera: PinholeCamera,
    config: LocalizationConfig | None = None,
    seek_inliers: int | None = None,
    up: np.ndarray | None = None,
) -> PnPResult:
    """T_map_camera from (N, 2) pixels and (N, 3) map points; success=False when there is no pose.

    ``seek_inliers``: RANSAC stops (before ``ransac_max_iterations``) once a pose with that many inliers
    would have been found with ``ransac_confidence``; for yes/no questions (early exit, rival views).
    ``up``: the map frame's up where the camera is (the matched views'); with ``upright_threshold_deg``
    set, the pose is solved on ``level_consensus``'s correspondences, and its inliers counted over all."""
    config = config or LocalizationConfig()
    if config.solver not in SOLVERS:
        raise LidarRelocError(
            f"unknown PnP solver {config.solver!r}, expected one of {SOLVERS}",
            source="LocalizationConfig.solver",
        )
    validate_camera(camera)
    points_2d = np.asarray(points_2d, np.float64)
    points_3d = np.asarray(points_3d, np.float64)
    if (
        points_2d.ndim != 2
        or points_2d.shape[1] != 2
        or points_3d.ndim != 2
        or points_3d.shape[1] != 3
        or len(points_2d) != len(points_3d)
    ):
        raise LidarRelocError(
            f"expected (N, 2) pixels and (N, 3) points, got {points_2d.shape} and {points_3d.shape}",
            source="estimate_pose",
        )
    if not (np.all(np.isfinite(points_2d)) and np.all(np.isfinite(points_3d))):
        raise LidarRelocError("correspondences contain NaN or inf", source="estimate_pose")
    n = len(points_2d)
    if n < MIN_CORRESPONDENCES:
        return _failed(n, config.solver)
    upright = up is not None and config.upright_threshold_deg is not None
    if seek_inliers is not None:
        sample = UPRIGHT_SAMPLE if upright else MINIMAL_SAMPLE
        needed = iterations_to_find(seek_inliers, n, config.ransac_confidence, sample)
        config = replace(config, ransac_max_iterations=max(1, min(config.ransac_max_iterations, needed)))
    ideal = undistort_points(points_2d, camera)
    threshold = threshold_px(camera, config)
    solve = _solve_poselib if config.solver == "poselib" else _solve_opencv
    solve_2d, solve_3d = ideal, points_3d
    if upright:
        assert up is not None  # upright implies it
        subset = level_consensus(ideal, points_3d, camera, up, config)
        if len(subset) < MIN_CORRESPONDENCES:
            return _failed(n, config.solver)
        solve_2d, solve_3d = ideal[subset], points_3d[subset]
    T_map_camera = solve(solve_2d, solve_3d, camera, config, threshold)
    if T_map_camera is None or not np.all(np.isfinite(T_map_camera)):
        return _failed(n, config.solver)
    errors = reprojection_errors(T_map_camera, ideal, points_3d, camera.K)
    inliers = errors < threshold
    covariance = None
    if config.covariance:
        covariance = pose_covariance(T_map_camera, ideal[inliers], points_3d[inliers], camera.K)
    return PnPResult(
        bool(inliers.sum() >= MIN_CORRESPONDENCES), T_map_camera, inliers, errors, covariance, config.solver
    )
