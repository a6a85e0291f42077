"""Dense refinement: maximize normalized mutual information between the camera image and the map's render.

After PnP, the pose is refined without keypoints (Wolcott & Eustice, IROS 2014; NID: Pascoe et al., BMVC
2015): the map is rendered at the current estimate, and the pose that makes the camera image most
informative about the render's intensities wins. What makes it robust here:

- **An image-to-image score over a rendered view.** The render at the current estimate (soft z-buffer:
  every pixel is the mean of the front surface's points) is back-projected, one 3D point per render pixel
  with its intensity; a candidate pose reprojects those points into the camera image and samples it. Every
  render pixel weighs the same, whatever the point density behind it, and a candidate costs one (N, 3)
  transform and one remap instead of a render. The template is re-rendered at the best pose at each level.
- **A coarse-to-fine pyramid** (``scales``): the cost landscape is smooth at 1/8 resolution and precise at
  1/4; steps halve level by level.
- **Several hypotheses**: the PnP pose plus shifts along the road (the camera's forward axis on the ground
  plane), the direction in which both PnP and NMI are weakest on a straight street.
- **Height, roll and pitch constrained from the local ground plane**: the plane is fitted to the map points
  under the camera; the search moves the camera along the plane and turns it about the plane's normal (3
  DOF), keeping its height above the plane and its tilt relative to it (the camera rides on a vehicle).
  ``ground_constrained=False`` searches all 6 DOF.
- **It must not make a good pose worse**: the refined pose is accepted only when the image-to-image NMI
  over a fresh render improves by ``min_relative_gain`` and the pose moved less than the bounds; the whole
  search is time-boxed (``time_budget_s``).

NMI (Studholme) = (H(A) + H(B)) / H(A, B) in [1, 2]; NID = 2 - NMI. The joint histogram bins the template
hard and the sampled camera values with linear (partial-volume) weights, so the score varies smoothly with
sub-pixel moves. Both images are histogram-equalized per level so that every bin is populated.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Protocol

import cv2
import numpy as np
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

from app.errors import CameraError, ImageError
from app.geometry import invert_pose, make_pose, pose_error
from app.io.types import PinholeCamera, scale_camera
from research.config import DenseRefineConfig
from research.invariant import camera_to_gray

GROUND_MIN_POINTS = 50
_SEARCH_DOFS = {
    True: (0, 1, 5),
    False: (0, 1, 2, 3, 4, 5),
}  # (tx, ty, tz, roll, pitch, yaw) in the ground frame


class RenderLike(Protocol):
    intensity: np.ndarray  # float32 (H, W) in [0, 1], NaN empty
    depth: np.ndarray  # float32 (H, W) camera z, 0 where no map point


class Renderer(Protocol):
    """What the refiner needs from the map: MapProjector's render_perspective (and points for the plane)."""

    def render_perspective(self, T_map_camera: np.ndarray, camera: PinholeCamera) -> RenderLike: ...


def _yaw_params(yaw_deg: float) -> np.ndarray:
    return np.array([0.0, 0.0, 0.0, 0.0, 0.0, yaw_deg])


class _OutOfTime(Exception):
    """Raised inside the optimizer's cost when the time box is spent."""


# ---------------------------------------------------------------------------------------------- the score
def joint_histogram(template_bins: np.ndarray, values: np.ndarray, bins: int) -> np.ndarray:
    """(bins, bins) joint histogram: template bin (int, hard) x sampled value in [0, bins - 1] (linear
    weights)."""
    low = np.floor(values).astype(np.int64)
    np.clip(low, 0, bins - 2, out=low)
    frac = np.clip(values - low, 0.0, 1.0)
    flat = template_bins.astype(np.int64) * bins + low
    hist = np.bincount(flat, weights=1.0 - frac, minlength=bins * bins)
    hist += np.bincount(flat + 1, weights=frac, minlength=bins * bins)
    return hist.reshape(bins, bins)


def normalized_mutual_information(hist: np.ndarray) -> float:
    """Studholme's NMI (H(A) + H(B)) / H(A, B) of a joint histogram; 1 for independent images, 2 at most."""
    total = hist.sum()
    if total <= 0:
        return 1.0
    p = hist / total

    def entropy(q: np.ndarray) -> float:
        q = q[q > 0]
        return float(-(q * np.log(q)).sum())

    h_joint = entropy(p.ravel())
    if h_joint <= 0:
        return 1.0
    return (entropy(p.sum(axis=1)) + entropy(p.sum(axis=0))) / h_joint


def image_nmi(a: np.ndarray, b: np.ndarray, mask: np.ndarray, bins: int = 24) -> float:
    """NMI between two same-size images over ``mask``: each is quantized into equal-population bins."""
    if a.shape != b.shape or mask.shape != a.shape:
        raise ImageError(f"image_nmi needs equal shapes, got {a.shape}, {b.shape}, mask {mask.shape}")
    if mask.sum() < bins:
        return 1.0
    a_bins = rank_bins(a[mask], bins)
    b_bins = rank_bins(b[mask], bins).astype(np.float64)
    return normalized_mutual_information(joint_histogram(a_bins, b_bins, bins))


def rank_bins(a: np.ndarray, bins: int) -> np.ndarray:
    """Equal-population bin (0..bins-1) of every value (ties broken by order)."""
    order = np.argsort(a, kind="stable")
    out = np.empty(a.size, np.int64)
    out[order] = (np.arange(a.size) * bins) // max(a.size, 1)
    return out


def sample_bilinear(image: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear samples of a float32 image at (u, v) pixel positions (cv2.remap, maps folded into rows of
    at most 4096 because remap's maps must be narrower than 32767 px)."""
    n = len(u)
    width = min(4096, max(n, 1))
    rows = -(-n // width)
    pad = rows * width - n
    map_u = np.pad(u.astype(np.float32), (0, pad)).reshape(rows, width)
    map_v = np.pad(v.astype(np.float32), (0, pad)).reshape(rows, width)
    return cv2.remap(image, map_u, map_v, interpolation=cv2.INTER_LINEAR).ravel()[:n]


# ------------------------------------------------------------------------------------------ ground plane
def fit_ground_plane(
    points_xyz: np.ndarray,
    up_hint: np.ndarray,
    inlier_m: float = 0.08,
    trials: int = 200,
    max_tilt_deg: float = 30.0,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray] | None:
    """RANSAC plane (normals within ``max_tilt_deg`` of ``up_hint``) refined by least squares on its inliers.

    Returns (unit normal pointing along ``up_hint``, a point on the plane), or None when there are too few
    points or no plausible plane. Clutter above the road (kerbs, cars, bushes) does not pull the fit.
    """
    points = np.asarray(points_xyz, np.float64).reshape(-1, 3)
    if len(points) < GROUND_MIN_POINTS:
        return None
    rng = np.random.default_rng(seed)
    sample = points[rng.choice(len(points), min(len(points), 4000), replace=False)]
    triplets = sample[rng.integers(0, len(sample), (trials, 3))]
    normals = np.cross(triplets[:, 1] - triplets[:, 0], triplets[:, 2] - triplets[:, 0])
    length = np.linalg.norm(normals, axis=1)
    ok = length > 1e-9
    normals = normals[ok] / length[ok, None]
    normals *= np.sign(normals @ up_hint)[:, None]
    plausible = normals @ up_hint > np.cos(np.radians(max_tilt_deg)) * np.linalg.norm(up_hint)
    normals, anchors = normals[plausible], triplets[ok][plausible, 0]
    if len(normals) == 0:
        return None
    distance = np.abs((sample[None, :, :] - anchors[:, None, :]) @ normals[..., None])[..., 0]
    best = int(np.argmax((distance < inlier_m).sum(axis=1)))
    normal, centre = normals[best], anchors[best]
    for _ in range(2):  # least squares on the inliers of all points
        keep = np.abs((points - centre) @ normal) < inlier_m
        if keep.sum() < GROUND_MIN_POINTS:
            return None
        centre = points[keep].mean(axis=0)
        normal = np.linalg.svd(points[keep] - centre, full_matrices=False)[2][2]
        normal = normal if normal @ up_hint > 0 else -normal
    return normal, centre


def ground_frame(T_map_camera: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """T_map_ground at the camera centre: z = plane normal, x = the camera's forward axis on the plane."""
    forward = T_map_camera[:3, 2] - (T_map_camera[:3, 2] @ normal) * normal
    if np.linalg.norm(forward) < 1e-6:  # looking straight down: any in-plane axis will do
        forward = T_map_camera[:3, 0] - (T_map_camera[:3, 0] @ normal) * normal
    forward /= np.linalg.norm(forward)
    return make_pose(np.column_stack([forward, np.cross(normal, forward), normal]), T_map_camera[:3, 3])


def perturbed_pose(T_map_ground: np.ndarray, T_ground_camera: np.ndarray, params: np.ndarray) -> np.ndarray:
    """Camera pose after moving it by params (tx, ty, tz m; roll, pitch, yaw deg) in the ground frame."""
    delta = make_pose(Rotation.from_euler("xyz", params[3:], degrees=True).as_matrix(), params[:3])
    return T_map_ground @ delta @ T_ground_camera


# ------------------------------------------------------------------------------------------ the refiner
@dataclass
class _Level:
    """One pyramid level: the scaled camera and the camera image (float, equalized, in bin units)."""

    camera: PinholeCamera
    query: np.ndarray


@dataclass
class _Template:
    """Render pixels back-projected at the pose they were rendered from."""

    T_map_camera: np.ndarray
    points_camera: np.ndarray  # (N, 3) float32
    bins: np.ndarray  # (N,) int64 equal-population intensity bins


@dataclass
class DenseRefineReport:
    """What the refiner did: scores at the start and at the result (fresh renders), the accepted pose or None,
    how many scores it evaluated, the elapsed time, and why it rejected (empty when accepted)."""

    nmi_start: float = 1.0
    nmi_refined: float = 1.0
    T_map_camera: np.ndarray | None = None
    evaluations: int = 0
    elapsed_s: float = 0.0
    reason: str = ""
    moved_m: float = 0.0
    moved_deg: float = 0.0
    hypotheses: list[tuple[float, float]] = field(default_factory=list)  # (along-track shift, coarse NMI)


class DenseNMIRefiner:
    """Refines a camera pose by maximizing NMI against map renders (plugs into the pipeline as its refiner).

    renderer: a MapProjector (render_perspective; ``cloud.xyz`` or ``point_tree`` for the ground plane).
    """

    name = "dense_nmi"

    def __init__(self, renderer: Renderer, config: DenseRefineConfig | None = None) -> None:
        self.renderer = renderer
        self.config = config or DenseRefineConfig()
        if not self.config.scales or min(self.config.scales) <= 0:
            raise CameraError(
                f"dense refinement scales must be positive, got {self.config.scales}",
                source="DenseRefineConfig.scales",
            )
        self.last_report: DenseRefineReport | None = None

    # -- the Refiner protocol of app.localization.views
    def refine(
        self,
        T_map_camera: np.ndarray,
        query_gray: np.ndarray,
        camera: PinholeCamera,
        view: object | None = None,  # noqa: ARG002 (the Refiner protocol's signature)
    ) -> np.ndarray | None:
        """The refined T_map_camera when it is clearly better than the input, else None (keep the input)."""
        report = self.refine_detailed(T_map_camera, query_gray, camera)
        self.last_report = report
        return report.T_map_camera

    def refine_detailed(
        self, T_map_camera: np.ndarray, image: np.ndarray, camera: PinholeCamera
    ) -> DenseRefineReport:
        """refine() with the full report. ``image``: gray u8 (used as is) or BGR u8 (``camera_input``
        applies)."""
        start = time.perf_counter()
        cfg = self.config
        T0 = np.asarray(T_map_camera, np.float64)
        gray = self._camera_gray(image, camera)
        levels = [self._level(gray, camera, s) for s in cfg.scales]
        report = DenseRefineReport()
        T_best = self._search(T0, levels, start + cfg.time_budget_s, report)
        final = levels[-1]
        report.nmi_start = self._render_score(T0, final)
        report.nmi_refined = self._render_score(T_best, final)
        report.moved_m, report.moved_deg = pose_error(T_best, T0)
        gain = (report.nmi_refined - report.nmi_start) / max(report.nmi_start - 1.0, 1e-9)
        if report.moved_m > cfg.max_shift_m or report.moved_deg > cfg.max_rotation_deg:
            report.reason = f"moved {report.moved_m:.2f} m / {report.moved_deg:.2f} deg, beyond the bounds"
        elif gain < cfg.min_relative_gain:
            report.reason = f"NMI gain {gain:+.3f} below {cfg.min_relative_gain}"
        else:
            report.T_map_camera = T_best
        report.elapsed_s = time.perf_counter() - start
        return report

    def align(
        self,
        T_map_camera: np.ndarray,
        image: np.ndarray,
        camera: PinholeCamera,
        time_budget_s: float | None = None,
    ) -> np.ndarray:
        """The NMI search alone (no acceptance test): the best-scoring pose near ``T_map_camera``. For start
        poses of keypoint matching, which validates what it is given."""
        gray = self._camera_gray(image, camera)
        levels = [self._level(gray, camera, s) for s in self.config.scales]
        budget = self.config.time_budget_s if time_budget_s is None else time_budget_s
        return self._search(
            np.asarray(T_map_camera, np.float64), levels, time.perf_counter() + budget, DenseRefineReport()
        )

    def heading_sweep(
        self, T_map_camera: np.ndarray, image: np.ndarray, camera: PinholeCamera, n_headings: int = 24
    ) -> list[tuple[float, np.ndarray]]:
        """(NMI, pose) of the camera turned about the local ground normal in ``n_headings`` steps all around
        from ``T_map_camera``'s heading, each scored over a fresh render at the coarsest level; best first.

        Picks the viewing direction where global descriptors cannot: a straight street looks alike forwards
        and backwards to VLAD over cross-modal features (retrieval's windows on kitti-odom04 point backwards
        for about half of the queries), not to NMI against a render. The NMI peak is a few degrees wide:
        start the sweep from the mapping vehicle's heading (a camera on a road vehicle drives along it, either
        way), or use enough headings. (Scoring several headings from one render's back-projected pixels is
        cheaper but biased: fewer overlapping pixels inflate the mutual information.)
        """
        gray = self._camera_gray(image, camera)
        level = self._level(gray, camera, self.config.scales[0])
        T_map_ground, T_ground_camera = self._ground(np.asarray(T_map_camera, np.float64))
        out = []
        for yaw in np.arange(n_headings) * (360.0 / n_headings):
            pose = perturbed_pose(T_map_ground, T_ground_camera, _yaw_params(yaw))
            out.append((self._render_score(pose, level), pose))
        return sorted(out, key=lambda item: -item[0])

    def _search(
        self, T0: np.ndarray, levels: list[_Level], deadline: float, report: DenseRefineReport
    ) -> np.ndarray:
        """Coarse-to-fine NMI maximization from T0 (hypotheses at the first level); returns the best pose."""
        cfg = self.config
        T_map_ground, T_ground_camera = self._ground(T0)
        dofs = _SEARCH_DOFS[cfg.ground_constrained]
        best = np.zeros(6)
        for depth_level, level in enumerate(levels):
            step = np.array([cfg.step_m] * 3 + [cfg.step_deg] * 3) / (2.0**depth_level)
            if depth_level == 0:
                starts = [np.array([shift, 0, 0, 0, 0, 0], float) for shift in cfg.along_track_hypotheses_m]
            else:
                starts = [best]
            results = []
            for params in starts:
                template = self._template(perturbed_pose(T_map_ground, T_ground_camera, params), level)
                if template is None:
                    continue
                score, params, n = self._pattern_search(
                    template, level, T_map_ground, T_ground_camera, params, step, dofs, deadline
                )
                report.evaluations += n
                results.append((score, params))
                if depth_level == 0:
                    report.hypotheses.append((float(params[0]), float(score)))
                if time.perf_counter() > deadline:
                    break
            if results:
                best = max(results, key=lambda r: r[0])[1]
            if time.perf_counter() > deadline:
                break
        return perturbed_pose(T_map_ground, T_ground_camera, best)

    # -- pieces
    def _camera_gray(self, image: np.ndarray, camera: PinholeCamera) -> np.ndarray:
        image = np.asarray(image)
        if image.ndim == 3:
            image = camera_to_gray(image, self.config.camera_input, source="query image")
        if image.dtype != np.uint8 or image.ndim != 2:
            raise ImageError(
                f"dense refinement needs a gray or BGR 8-bit image, got {image.dtype} {image.shape}",
                source="query image",
            )
        if image.shape != (camera.height, camera.width):
            raise CameraError(
                f"camera is {camera.width}x{camera.height} but the image is "
                f"{image.shape[1]}x{image.shape[0]}",
                source="query image",
            )
        return image

    def _level(self, gray: np.ndarray, camera: PinholeCamera, scale: float) -> _Level:
        width, height = max(8, round(camera.width * scale)), max(8, round(camera.height * scale))
        small = cv2.resize(gray, (width, height), interpolation=cv2.INTER_AREA)
        equalized = cv2.equalizeHist(small).astype(np.float32) * np.float32((self.config.bins - 1) / 255.0)
        sx = width / camera.width
        return _Level(scale_camera(camera, sx, width, height), equalized)

    def _ground(self, T0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        up_hint = -T0[:3, 1]  # camera y points down
        normal = up_hint / np.linalg.norm(up_hint)
        points = self._points_near(T0[:3, 3], self.config.ground_radius_m)
        if points is not None and len(points):
            rel = points - T0[:3, 3]
            height = rel @ normal
            horizontal = np.linalg.norm(rel - height[:, None] * normal, axis=1)
            below = (height < -0.5) & (height > -4.0) & (horizontal < self.config.ground_radius_m)
            fitted = fit_ground_plane(points[below], normal)
            if fitted is not None and fitted[0] @ normal > np.cos(np.radians(20.0)):
                normal = fitted[0]
        T_map_ground = ground_frame(T0, normal)
        return T_map_ground, invert_pose(T_map_ground) @ T0

    def _points_near(self, centre: np.ndarray, radius_m: float) -> np.ndarray | None:
        tree = getattr(self.renderer, "point_tree", None)
        if tree is not None:
            ids = tree.query_ball_point(centre, radius_m + 4.0)
            return np.asarray(tree.data)[ids] if ids else None
        cloud = getattr(self.renderer, "cloud", None)
        if cloud is None:
            return None
        near = np.linalg.norm(cloud.xyz - centre, axis=1) < radius_m + 4.0
        return cloud.xyz[near]

    def _template(self, T_map_camera: np.ndarray, level: _Level) -> _Template | None:
        render = self.renderer.render_perspective(T_map_camera, level.camera)
        valid = (render.depth > 0) & np.isfinite(render.intensity)
        if valid.sum() < self.config.min_valid_pixels:
            return None
        v, u = np.nonzero(valid)
        z = render.depth[valid].astype(np.float32)
        cam = level.camera
        points = np.column_stack([(u - cam.cx) / cam.fx * z, (v - cam.cy) / cam.fy * z, z]).astype(np.float32)
        return _Template(T_map_camera, points, rank_bins(render.intensity[valid], self.config.bins))

    def _score(self, template: _Template, T_map_camera: np.ndarray, level: _Level) -> float:
        relative = (invert_pose(T_map_camera) @ template.T_map_camera).astype(np.float32)
        p = template.points_camera @ relative[:3, :3].T + relative[:3, 3]
        cam = level.camera
        z = p[:, 2]
        front = z > 0.1
        u = np.where(front, p[:, 0] / np.where(front, z, 1) * cam.fx + cam.cx, -10.0).astype(np.float32)
        v = np.where(front, p[:, 1] / np.where(front, z, 1) * cam.fy + cam.cy, -10.0).astype(np.float32)
        inside = (u >= 0) & (u <= cam.width - 1) & (v >= 0) & (v <= cam.height - 1)
        if inside.sum() < self.config.min_valid_pixels:
            return 1.0
        sampled = sample_bilinear(level.query, u[inside], v[inside])
        return normalized_mutual_information(
            joint_histogram(template.bins[inside], sampled.astype(np.float64), self.config.bins)
        )

    def _pattern_search(
        self,
        template: _Template,
        level: _Level,
        T_map_ground: np.ndarray,
        T_ground_camera: np.ndarray,
        params: np.ndarray,
        step: np.ndarray,
        dofs: tuple[int, ...],
        deadline: float,
    ) -> tuple[float, np.ndarray, int]:
        """Nelder-Mead over the free DOF from a simplex of the level's steps (it follows the coupled valleys
        of lateral shift and yaw better than axis moves), stopped by the step floor or the deadline."""
        cfg = self.config
        free = list(dofs)
        minimum = np.array([cfg.min_step_m] * 3 + [cfg.min_step_deg] * 3)[free]
        scale = step[free]
        base = params.copy()
        n = 0

        def cost(x: np.ndarray) -> float:
            nonlocal n
            n += 1
            if time.perf_counter() > deadline:
                raise _OutOfTime
            trial = base.copy()
            trial[free] = base[free] + x * scale
            if np.linalg.norm(trial[:3]) > cfg.max_shift_m or np.abs(trial[3:]).max() > cfg.max_rotation_deg:
                return -1.0  # outside the search bounds: as bad as independent images
            return -self._score(template, perturbed_pose(T_map_ground, T_ground_camera, trial), level)

        simplex = np.vstack([np.zeros(len(free)), np.eye(len(free))])
        best_x, best_cost = np.zeros(len(free)), None
        try:
            best_cost = cost(best_x)
            result = minimize(
                cost,
                best_x,
                method="Nelder-Mead",
                options={
                    "initial_simplex": simplex,
                    "xatol": float((minimum / scale).min()),
                    "fatol": 1e-5,
                    "maxfev": 400,
                },
            )
            if result.fun < best_cost:
                best_x, best_cost = result.x, float(result.fun)
        except _OutOfTime:
            pass
        out = base.copy()
        out[free] = base[free] + best_x * scale
        return (-best_cost if best_cost is not None else 1.0), out, n

    def _render_score(self, T_map_camera: np.ndarray, level: _Level) -> float:
        """Image-to-image NMI between a fresh render at the pose and the camera image, over the render's
        pixels."""
        template = self._template(T_map_camera, level)
        if template is None:
            return 1.0
        return self._score(template, T_map_camera, level)
