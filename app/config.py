"""Every tunable of the method, one frozen dataclass per stage (service runtime settings: app.settings)."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, TypeVar

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

Section = TypeVar("Section", bound="DataclassInstance")


class ConfigOverrideError(ValueError):
    """An override names an unknown setting or gives it a value of the wrong type."""


def override_config(section: Section, overrides: dict[str, Any], where: str = "") -> Section:
    """``section`` with ``overrides`` applied, each value validated against its field's type (pydantic)."""
    from pydantic import TypeAdapter, ValidationError

    prefix = where or type(section).__name__
    known = {f.name for f in dataclasses.fields(section)}
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise ConfigOverrideError(f"{prefix}: unknown setting(s) {unknown} (known: {sorted(known)})")
    merged = {**dataclasses.asdict(section), **overrides}
    try:
        return TypeAdapter(type(section)).validate_python(merged)
    except ValidationError as exc:
        first = exc.errors()[0]
        field = ".".join(str(p) for p in first["loc"])
        raise ConfigOverrideError(f"{prefix}.{field}: {first['msg']}") from None


def parse_assignments(assignments: list[str]) -> dict[str, dict[str, Any]]:
    """``["localization.min_inliers=30"]`` -> {"localization": {"min_inliers": 30}}; JSON values, else str."""
    sections: dict[str, dict[str, Any]] = {}
    for text in assignments:
        key, sep, raw = text.partition("=")
        section, dot, field = key.strip().partition(".")
        if not sep or not dot or not section or not field:
            raise ConfigOverrideError(f"--set {text!r}: expected section.field=value")
        try:
            value = json.loads(raw)
        except ValueError:
            value = raw
        sections.setdefault(section, {})[field] = value
    return sections


@dataclass(frozen=True)
class MapBuildConfig:
    """Turning scans (or an uploaded cloud) into a map cloud. See app/io/mapbuild.py."""

    voxel_size_m: float = 0.05
    # Drop points in cells seen by fewer than static_min_scans scans (0: off): moving cars leave trails.
    static_cell_m: float = 0.30
    static_min_scans: int = 3
    ring_normalization: bool = True
    n_rings: int = 64


@dataclass(frozen=True)
class ProjectionConfig:
    """Offline map projection into HEC panoramas and the per-query perspective renderer."""

    interval_m: float = 1.0
    radius_m: float = 50.0
    face_px: int = 480
    hec: bool = True  # False: plain perspective cube faces (ablation)
    equalization: bool = True  # histogram equalization over the whole map's intensities
    # Mean intensity per cube of this size after equalization (0: off): a surface's returns agree.
    intensity_voxel_m: float = 0.0
    clahe: bool = True
    clahe_clip: float = 2.5
    clahe_tiles: int = 8
    # Splat radius px = clip(floor(splat_radius_m * focal_px / depth_m), 0, splat_max_px): a fixed footprint.
    splat_radius_m: float = 0.03
    splat_max_px: int = 4
    near_m: float = 0.1  # points closer than this to the projection centre (range or camera z) are dropped
    median_ksize: int = 0  # median filter on the 8-bit image after CLAHE (0/1: off; 3: 3x3)
    # Soft z-buffer: pixel value = mean intensity of the points within this depth band of the nearest one.
    soft_zbuffer: bool = True
    depth_band_m: float = 0.2
    depth_band_rel: float = 0.03
    # Hole filling: fill an empty pixel only when at least this many of its 8 neighbours are filled.
    fill_min_neighbours: int = 3
    # Depth-edge channel (0: off): map pixels on a depth discontinuity are lifted towards white, at most
    # this fraction of 255; the geometry (poles, kerbs, outlines) a camera sees where intensity is speckle.
    depth_edge_weight: float = 0.0
    depth_edge_log_step: float = 0.3  # log-depth step per pixel (normalized Sobel) drawn at full weight


# Stage-1 upsampling per matcher: ALIKED finds too few keypoints on the working query at 1x (docs/results.md).
STAGE1_UPSAMPLE_BY_BACKEND = {"aliked": 2.0}


@dataclass(frozen=True)
class LocalizationConfig:
    """Fine relocalization: two-stage matching, lifting to 3D, covisibility filter, PnP (app/localization)."""

    max_keypoints: int = 1024  # stage 1, per image (the query reuses retrieval's features when it can)
    # Stage 1 runs at working resolution x this (None: STAGE1_UPSAMPLE_BY_BACKEND, else 1; 1 reuses
    # retrieval's features): fixed-threshold detectors find few keypoints on the small working query.
    stage1_upsample: float | None = None
    crop_max_keypoints: int = 1024  # stage 2, per crop
    # Matches scored below this are dropped in both stages (None: keep all; LighterGlue's own cut is 0.1).
    min_match_score: float | None = None
    # Stage 1 matches only query keypoints within the elevations the map covers, widened by this margin.
    query_elevation_margin_deg: float = 3.0
    # Windows keep the rows in the query's vertical FOV plus this margin (camera assumed level; None: all).
    window_elevation_margin_deg: float | None = 10.0
    # Stage 1 matches the database's stored per-face features instead of extracting on each window (faster).
    stored_map_features: bool = False
    # DBSCAN over stage-1 matches' (query x, y, map x, y) working px; views with small clusters are dropped.
    two_stage: bool = True
    cluster_eps_px: float = 48.0
    cluster_min_samples: int = 4
    min_cluster_matches: int = 8
    crop_margin_frac: float = 0.15  # of the box size, on each side
    crop_margin_px: int = 16
    crop_max_side_px: int = 1024  # both crops are zoomed by one common factor, capped by this
    dedup_px: float = 2.0  # stage-2 matches this close (query and map side) to a kept match are duplicates
    lift_radius_px: int = 2  # a keypoint on an empty pixel takes the nearest valid pixel within this radius
    # Sub-pixel lifting: average the nearest-projecting points on the same surface, not the z-buffer's winner.
    subpixel_lift: bool = True
    subpixel_radius_px: int = 4
    subpixel_neighbours: int = 3
    subpixel_band_m: float = 0.25
    subpixel_band_rel: float = 0.05
    covisibility_filter: bool = True
    # Points seen from fewer panoramas (capped at the map's count) are dropped: transient or grazing.
    min_covisibility: int = 3
    # PnP: "poselib" (LO-RANSAC + LM), "opencv_magsac" or "opencv_accurate" (USAC + solvePnPRefineLM).
    solver: str = "poselib"
    ransac_threshold_deg: float = 0.5  # inlier threshold as an angle: fx * tan(threshold) pixels
    ransac_confidence: float = 0.9999
    ransac_max_iterations: int = 10000
    # Set (e.g. 1.5): a level camera (PoseLib's 2-point up2p RANSAC about the matched views' up) must
    # explain the matches within this angle, and PnP runs on those only; wider than the inlier threshold,
    # since KITTI's camera sits 0.6-1.5 deg off its panorama's level. Chance inliers of wrong poses fell
    # (kitti-raw0005: <= 23 against <= 40), but RR moved by one query either way and one look-alike got
    # through without a prior (docs/results.md, stop 39). None (default): P3P on every match.
    upright_threshold_deg: float | None = None
    # Multi-frame queries: started from this frame's own answer (where it passed alone), the joint RANSAC
    # stops after this many iterations. None (default): no start pose, ransac_max_iterations. 1000 cut the
    # joint PnP from ~0.6 s to ~0.07 s but let a look-alike answer through twice without a prior
    # (docs/results.md, stop 25).
    rig_seeded_iterations: int | None = None
    refine_iterations: int = 100
    # Above the most inliers a wrong KITTI pose had (docs/results.md).
    min_inliers: int = 50
    min_inlier_ratio: float = 0.1
    # Multi-frame answers (two or more frames joined) also need this many joint inliers (0: off). 150 took
    # wrong joint answers from 8 to 1 but right ones from 168 to 153, most on kitti-raw0005 (docs/results.md).
    min_joint_inliers: int = 0
    # "auto": the model folder's gate.json decides (threshold or min_confidence); "thresholds": the two above.
    gate: str = "auto"
    min_confidence: float | None = None
    # The pose must lie near, face like and be as level as a matched view (None: no bound; docs/decisions.md).
    max_view_distance_m: float | None = 20.0
    max_view_angle_deg: float | None = 60.0
    # 5: refused 7 of 11 wrong KITTI answers (6-7.7 deg off) and no right one (docs/results.md); raise it
    # for cameras that tilt on their own (handheld, pan-tilt).
    max_tilt_deg: float | None = 5.0
    covariance: bool = True
    # A pose beyond the prior's radius + this (or heading tolerance + prior_margin_deg) is outside_prior.
    # 1 m: a right answer (within 1 m) for a camera at the prior's edge may lie that far beyond it; with 0,
    # a query 9.99 m from its 10 m prior's centre was refused in 7 runs with 51-178 inliers, and 1 m let
    # no wrong pose through on either KITTI street (docs/results.md, stop 38). None: no check.
    prior_margin_m: float | None = 1.0
    prior_margin_deg: float = 0.0
    # A view > rival_distance_m off with more inliers than every agreeing view: ambiguous (docs/decisions.md).
    rival_distance_m: float | None = 3.0
    rival_min_inliers: int = 25
    # Tracking: match the tracking_views panoramas nearest the pose guess, no retrieval (docs/results.md).
    tracking_views: int = 2
    # Stop matching candidates once a consistent pose has this many inliers (None: all; docs/results.md).
    early_exit_inliers: int | None = 150
    # Stage-1 features of this many map windows are kept per served map (0: extract every time): a robot's
    # next frames match the same windows. ~0.27 MB each with XFeat (1024 x 64 float32).
    map_feature_cache: int = 128


@dataclass(frozen=True)
class SyntheticTownConfig:
    """The procedural test town of app/synthetic (layout, sensors, query day), all drawn from ``seed``."""

    seed: int = 0
    # Layout: a blocks_x x blocks_y grid (plus an outer ring) of streets, so the drive can loop and revisit.
    blocks_x: int = 3
    blocks_y: int = 3
    block_size_m: float = 60.0
    street_width_m: float = 12.0  # kerb to kerb: 2 driving lanes + 2 parking strips
    sidewalk_width_m: float = 3.5
    building_height_m: tuple[float, float] = (6.0, 24.0)
    parked_car_density: float = 0.5  # probability that a parking slot (6 m) holds a car
    # Probability per sidewalk of each kind of junction clutter: bollard rows, bicycle stands, cabinets,
    # traffic-light poles (0: none, the general model's towns).
    street_clutter: float = 0.0
    tree_spacing_m: float = 14.0  # along the streets that have trees (about half of them)
    map_length_m: float = 400.0
    drive_speed_mps: float = 8.0
    scan_rate_hz: float = 10.0
    lidar_height_m: float = 1.73
    lidar_beams: int = 32
    lidar_vfov_deg: tuple[float, float] = (2.0, -24.8)  # (top beam, bottom beam) elevation
    lidar_azimuth_steps: int = 1024  # firings per revolution
    lidar_range_m: float = 80.0
    lidar_range_noise_m: float = 0.02  # Gaussian, 1 sigma
    lidar_angle_noise_deg: float = 0.02  # beam pointing jitter, 1 sigma (points land off the surface)
    lidar_intensity_noise: float = (
        0.03  # relative speckle, 1 sigma (a tenth of it is added as absolute noise)
    )
    lidar_ring_gain_spread: float = 0.08  # per-laser gain, 1 sigma: the banding per-ring normalization fixes
    lidar_intensity_levels: int = 256  # quantization of intensity in [0, 1]
    lidar_keep_fraction: float = 1.0  # random thinning of the returns (LiDAR density knob)
    # Per-town log-normal spread (1 sigma) of each material's NIR gain and exponent: streets differ in paint,
    # facades and vegetation at 905 nm, so no camera-to-LiDAR brightness order holds across towns. 0: off.
    lidar_response_jitter: float = 0.0
    map_voxel_m: float = 0.05  # the written map is voxel-averaged at this size (0: every return)
    # Query camera (KITTI cam2-like by default), on a drive along the mapped streets.
    camera_width: int = 1226
    camera_height: int = 370
    camera_fx: float = 707.0912
    camera_fy: float = 707.0912
    camera_cx: float = 601.8873
    camera_cy: float = 183.1104
    camera_height_m: float = 1.65
    query_count: int = 10
    query_lateral_offset_m: float = 1.5  # uniform in +-this from the mapping drive's lane
    query_heading_change_deg: float = 10.0  # uniform in +-this from the road direction
    query_tilt_deg: float = 1.0  # pitch and roll jitter, 1 sigma
    query_reverse_fraction: float = 0.0  # share of queries facing against the mapping drive's direction
    # Query day: appearance_change (0..1) adds shadows, colour cast, exposure error, weathering, moved cars.
    appearance_change: float = 0.5
    sun_elevation_deg: float = 40.0  # lowered by up to 25 deg as appearance_change grows
    sun_azimuth_deg: float | None = None  # None: drawn from the seed
    exposure: float = 1.0
    gamma: float = 2.2
    camera_noise: float = 0.01  # sensor noise, 1 sigma, on [0, 1] pixel values
    camera_blur_px: float = 0.0  # Gaussian blur sigma in px (0: none)


@dataclass(frozen=True)
class RetrievalConfig:
    """Coarse retrieval: window descriptors, prior filtering, covisibility clustering (app/retrieval)."""

    # Window descriptor: "vlad" (vocabulary k-means-trained on the map's panoramas) or "mean" (normed sum).
    descriptor: str = "vlad"
    vocabulary_size: int = 32
    kmeans_iterations: int = 20
    kmeans_max_training_points: int = 100_000
    power_norm_alpha: float = 0.5  # signed power normalization after intra-normalization; 1.0 = off
    pca_dim: int = 0  # 0 = no PCA; otherwise PCA-whitening (faiss.PCAMatrix) to this many dimensions
    # Storage of the window descriptors: "float16" (scalar quantizer; same per-query results as float32 on
    # both KITTI streets, half the memory and disk) or "float32" (flat index; maps built before it).
    index_precision: str = "float16"
    # Re-rank the top-K by mutual-NN local matches (cosine >= rerank_min_similarity) with the best window.
    rerank: bool = False
    rerank_min_similarity: float = 0.5
    # Windows every window_stride_px columns (at face_px 480), as wide as the query's HFOV (this camera's).
    window_stride_px: int = 40
    window_hfov_deg: float = 80.0
    window_elevation_deg: tuple[float, float] = (-15.0, 15.0)
    # Query keypoints in rows the map barely covers (valid fraction < this) leave the descriptor; 0: keep all.
    min_row_coverage: float = 0.2
    query_max_keypoints: int = 1024
    top_k: int = 50  # capped by the number of panoramas (after prior filtering)
    top_k_prime: int = 5
    # Heading voting: mutual-NN matches vote the window heading (the descriptor's often faces wrong).
    heading_vote: bool = True
    heading_vote_candidates: int = 30
    heading_vote_bin_deg: float = 4.0
    heading_vote_elevation_tol_deg: float = 6.0  # camera and LiDAR see a nearby point at similar elevations
    # Geometric verification (app/retrieval/verification.py): the first verify_candidates hits after heading
    # voting re-ranked by the PnP inliers of their mutual-NN matches near the voted heading; 0: off.
    verify_candidates: int = 0
    verify_ransac_iterations: int = 1000
    verify_threshold_deg: float = 0.5  # inlier threshold as an angle, as localization.ransac_threshold_deg
    verify_azimuth_margin_deg: float = 20.0  # map keypoints within hfov / 2 + this of the voted heading
    verify_noise_sigmas: float = 2.0  # promoted: inliers >= m + this x sqrt(m), m: their median
    # Covisibility clustering: DBSCAN over the top-K projection positions, sample_weight = similarity / max.
    clustering: bool = True
    cluster_eps_m: float = 3.0
    cluster_min_weight: float = 1.0  # DBSCAN min_samples, in units of the normalized similarity
    # Streamed queries: an earlier frame supports a candidate with its own best candidate within this many
    # metres of where the odometry puts it (app/retrieval/sequence.py); None: each frame retrieves alone.
    sequence_support_m: float | None = 4.0
    seed: int = 0


@dataclass(frozen=True)
class MapDatabaseConfig:
    """Everything that decides the content of a map database (stored in its manifest). See app/storage."""

    projection: ProjectionConfig = ProjectionConfig()
    retrieval: RetrievalConfig = RetrievalConfig()
    backend: str = "xfeat"
    max_keypoints_per_face: int = 1024
    # A keypoint on an empty pixel takes the nearest valid pixel within this radius, else it is dropped.
    lift_radius_px: float = 3.0
    # Stored float descriptors: "float32", or "float16" (half the feature bytes; read back as float32).
    descriptor_precision: str = "float32"
    # False: panorama images and point indices are not stored; a request renders them from the stored points
    # (the same bytes) into a small cache. ~0.9 MB less per panorama on disk, a render per uncached candidate.
    store_panoramas: bool = True


@dataclass(frozen=True)
class CameraInputConfig:
    """The camera image as the cross-modal matcher sees it. See app/features/camera_input.py."""

    mode: str = "gray_clahe"  # "gray" or "gray_clahe" (the pipeline's query preprocessing)
    clahe_clip: float = 2.5
    clahe_tiles: int = 8


@dataclass(frozen=True)
class AdaptationConfig:
    """Per-map fine-tuning of a copy of XFeat's descriptor path (app/features/adapt); detection is kept."""

    # "block3" (block3-5 and fusion: the 1/8-resolution part) or "fusion" (cheaper, less capacity).
    branch: str = "block3"
    # A second branch copy for map images (xfeat_map.onnx): camera and LiDAR renders each get their own path.
    # None: as the start model (asymmetric when it has a map branch), else one branch for both.
    asymmetric: bool | None = None
    iterations: int = 5000
    learning_rate: float = 1e-4
    # Pairs at these fractions of the camera resolution (the matcher meets several); one pair per step.
    scales: tuple[float, ...] = (0.5, 0.7, 1.0)
    crop_px: tuple[int, int] = (160, 512)  # (height, width), multiples of 32
    min_valid_fraction: float = 0.15  # a crop must have at least this share of render pixels on the map
    points_per_crop: int = 768  # correspondences sampled per crop (detected keypoints first, then uniform)
    # Camera crop shifted up to this fraction against the render crop: position is no shortcut (0: aligned).
    max_shift_frac: float = 0.25
    temperature: float = 0.05  # InfoNCE temperature on cosine similarities
    negative_radius_px: float = 8.0  # sampled points closer than this are not used as each other's negatives
    keep_weight: float = 0.5  # weight of mean(1 - cos(adapted, original)): stay where LighterGlue was trained
    augment: float = 0.0  # photometric augmentation strength of each crop pair (0: none; pairs.augment_crops)
    # torch intra-op threads; more were much slower on a shared machine (docs/results.md).
    threads: int = 1
    seed: int = 0
    camera_input: CameraInputConfig = CameraInputConfig()
    # "map": the uploaded poses are the cameras' T_map_camera, the training labels. "odometry": only their
    # relative motion is trusted (a drive over a LiDAR-only map): the job localizes the images on the map's
    # current model first, as streamed multi-frame queries, and trains on its own confident answers.
    poses: str = "map"
    label_frames: int = 5  # each image's joint query takes it and the label_frames - 1 images before it
    # An answer becomes a label with at least this many joint inliers: label accuracy decides what training
    # gains (docs/results.md, stop 28).
    label_min_inliers: int = 150
    label_prior_radius_m: float = 10.0  # the prior around each uploaded prior position, where given
    min_labels: int = 3  # fewer confident answers fail the job: nothing to adapt on
    # Images within this much odometry path of a label get its pose moved by the odometry (0: off).
    label_odometry_reach_m: float = 0.0


BACKENDS = ("xfeat", "aliked", "sift", "orb")  # every feature backend (app.features builds them)


@dataclass(frozen=True)
class MethodConfig:
    """Every stage's settings. ``map`` decides a map database's content (its projection and retrieval too)."""

    mapbuild: MapBuildConfig = MapBuildConfig()
    map: MapDatabaseConfig = MapDatabaseConfig()
    localization: LocalizationConfig = LocalizationConfig()
    adaptation: AdaptationConfig = AdaptationConfig()

    @property
    def projection(self) -> ProjectionConfig:
        return self.map.projection

    @property
    def retrieval(self) -> RetrievalConfig:
        return self.map.retrieval


# Named presets: overrides over the defaults, as {section: {field: value}}; figures in docs/results.md.
PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    # The method's defaults (the general model of new maps; early exit at 150 inliers).
    "default": {},
    # A per-map adapted model (train-features): matches scored < 0.3 dropped, faster (docs/results.md).
    "adapted-fast": {"localization": {"min_match_score": 0.3}},
    # Every retrieved candidate matched (no early exit): the baseline of tests/benchmarks/bench_latency.py.
    "full-matching": {"localization": {"early_exit_inliers": None}},
}
# Where each section lives in MethodConfig (projection and retrieval are parts of the map's config).
SECTIONS = ("mapbuild", "map", "projection", "retrieval", "localization", "adaptation")

# (low, high, low inclusive, high inclusive), None = unbounded: a bad value would break every later query.
RANGES: dict[str, dict[str, tuple[float | None, float | None, bool, bool]]] = {
    "localization": {
        "max_keypoints": (1, None, True, True),
        "stage1_upsample": (0, 4, False, True),
        "crop_max_keypoints": (1, None, True, True),
        "min_match_score": (0, 1, True, True),
        "query_elevation_margin_deg": (0, 90, True, True),
        "window_elevation_margin_deg": (0, 90, True, True),
        "cluster_eps_px": (0, None, False, True),
        "cluster_min_samples": (1, None, True, True),
        "min_cluster_matches": (0, None, True, True),
        "crop_margin_frac": (0, 1, True, True),
        "crop_margin_px": (0, None, True, True),
        "crop_max_side_px": (32, None, True, True),  # app.features.runtime.MIN_IMAGE_SIDE
        "dedup_px": (0, None, True, True),
        "lift_radius_px": (0, 32, True, True),
        "subpixel_radius_px": (0, 32, True, True),
        "subpixel_neighbours": (1, None, True, True),
        "subpixel_band_m": (0, None, True, True),
        "subpixel_band_rel": (0, 1, True, True),
        "min_covisibility": (0, None, True, True),
        "min_confidence": (0, 1, True, True),
        "ransac_threshold_deg": (0, 90, False, False),
        "upright_threshold_deg": (0, 90, False, False),
        "ransac_confidence": (0, 1, True, True),
        "ransac_max_iterations": (1, None, True, True),
        "rig_seeded_iterations": (1, None, True, True),
        "refine_iterations": (0, None, True, True),
        "min_inliers": (0, None, True, True),
        "min_inlier_ratio": (0, 1, True, True),
        "min_joint_inliers": (0, None, True, True),
        "max_view_distance_m": (0, None, False, True),
        "max_view_angle_deg": (0, 180, True, True),
        "max_tilt_deg": (0, 180, True, True),
        "prior_margin_m": (0, None, True, True),
        "prior_margin_deg": (0, 180, True, True),
        "rival_distance_m": (0, None, True, True),
        "rival_min_inliers": (0, None, True, True),
        "tracking_views": (1, 20, True, True),
        "early_exit_inliers": (1, None, True, True),
        "map_feature_cache": (0, 4096, True, True),
    },
    "map": {"max_keypoints_per_face": (1, None, True, True)},
    "adaptation": {
        "augment": (0, 1, True, True),
        "label_frames": (1, 10, True, True),
        "label_min_inliers": (0, None, True, True),
        "label_prior_radius_m": (0, None, False, True),
        "min_labels": (1, None, True, True),
        "label_odometry_reach_m": (0, None, True, True),
    },
    "projection": {
        "interval_m": (0, None, False, True),
        "radius_m": (0, None, False, True),
        "face_px": (32, 4096, True, True),
        "intensity_voxel_m": (0, 5, True, True),
        "depth_edge_weight": (0, 1, True, True),
        "depth_edge_log_step": (0, None, False, True),
    },
    "retrieval": {
        "sequence_support_m": (0, None, False, True),
        "verify_candidates": (0, None, True, True),
        "verify_ransac_iterations": (1, None, True, True),
        "verify_threshold_deg": (0, 90, False, False),
        "verify_azimuth_margin_deg": (0, 180, True, True),
        "verify_noise_sigmas": (0, None, True, True),
    },
}
CHOICES: dict[str, dict[str, tuple[str, ...]]] = {
    "localization": {
        "solver": ("poselib", "opencv_magsac", "opencv_accurate"),
        "gate": ("auto", "thresholds"),
    },
    "map": {"backend": BACKENDS, "descriptor_precision": ("float32", "float16")},
    "adaptation": {"branch": ("block3", "fusion"), "poses": ("map", "odometry")},
    "retrieval": {"descriptor": ("vlad", "mean"), "index_precision": ("float32", "float16")},
}


def _range_text(low: float | None, high: float | None, low_in: bool, high_in: bool) -> str:
    if high is None:
        return f"must be {'>=' if low_in else '>'} {low:g}"
    return f"must lie in {'[' if low_in else '('}{low:g}, {high:g}{']' if high_in else ')'}"


def check_section(name: str, section: Any, prefix: str = "") -> None:
    """ConfigOverrideError naming ``prefix + name.field``: a value outside CHOICES / RANGES or not finite."""
    import math

    for field in dataclasses.fields(section):
        value = getattr(section, field.name)
        where = f"{prefix}{name}.{field.name}"
        choices = CHOICES.get(name, {}).get(field.name)
        if choices is not None and value not in choices:
            raise ConfigOverrideError(f"{where}: {value!r} is not one of {list(choices)}")
        if value is None or isinstance(value, bool) or not isinstance(value, int | float):
            continue
        if isinstance(value, float) and not math.isfinite(value):
            raise ConfigOverrideError(f"{where}: must be a finite number, got {value}")
        if field.name in RANGES.get(name, {}):
            low, high, low_in, high_in = RANGES[name][field.name]
            above = low is None or (value >= low if low_in else value > low)
            below = high is None or (value <= high if high_in else value < high)
            if not (above and below):
                raise ConfigOverrideError(
                    f"{where}: {_range_text(low, high, low_in, high_in)}, got {value:g}"
                )


def section_from_assignments(section: Section, name: str, assignments: list[str]) -> Section:
    """``section`` (the section called ``name``) with ``--set name.field=value`` assignments applied and
    checked; an assignment to another section is refused (a script that takes one section only)."""
    sections = parse_assignments(assignments)
    others = sorted(set(sections) - {name})
    if others:
        raise ConfigOverrideError(f"--set: only {name}.FIELD=VALUE applies here, got section(s) {others}")
    updated = override_config(section, sections.get(name, {}), name)
    check_section(name, updated)
    return updated


def section_of(config: MethodConfig, name: str) -> Any:
    return getattr(config.map, name) if name in ("projection", "retrieval") else getattr(config, name)


def apply_overrides(
    config: MethodConfig, sections: dict[str, dict[str, Any]], prefix: str = ""
) -> MethodConfig:
    """``config`` with ``{section: {field: value}}`` applied and every touched section checked."""
    unknown = sorted(set(sections) - set(SECTIONS))
    if unknown:
        raise ConfigOverrideError(
            f"{prefix.rstrip('.') or 'settings'}: unknown section(s) {unknown} (known: {list(SECTIONS)})"
        )
    for name in SECTIONS:  # the map's own fields first: projection / retrieval then replace inside it
        if name not in sections:
            continue
        overrides = dict(sections[name])
        if name == "map":
            nested = {k for k in overrides if k in ("projection", "retrieval")}
            if nested:
                raise ConfigOverrideError(f"{prefix}map: set {sorted(nested)} as their own sections")
        updated = override_config(section_of(config, name), overrides, f"{prefix}{name}")
        check_section(name, updated, prefix)
        if name in ("projection", "retrieval"):
            config = dataclasses.replace(config, map=dataclasses.replace(config.map, **{name: updated}))
        else:
            config = dataclasses.replace(config, **{name: updated})
    return config


def resolve_config(
    preset: str | None = None, sections: dict[str, dict[str, Any]] | None = None, prefix: str = ""
) -> MethodConfig:
    """The preset's settings (default: "default") with ``sections`` on top."""
    name = preset or "default"
    if name not in PRESETS:
        raise ConfigOverrideError(f"{prefix}preset: unknown preset {name!r} (known: {list(PRESETS)})")
    config = apply_overrides(MethodConfig(), PRESETS[name], prefix)
    return apply_overrides(config, sections or {}, prefix)


def preset_names() -> list[str]:
    return list(PRESETS)


class MapParamsError(ConfigOverrideError):
    """A map's ``params`` JSON names an unknown preset or setting, or gives one a bad value."""


# Top-level keys of a map's params that stand for a field of a section.
PARAMS_SHORTCUTS = {
    "interval_m": ("projection", "interval_m"),
    "radius_m": ("projection", "radius_m"),
    "face_px": ("projection", "face_px"),
    "backend": ("map", "backend"),
    "max_keypoints_per_face": ("map", "max_keypoints_per_face"),
    "descriptor_precision": ("map", "descriptor_precision"),
    "store_panoramas": ("map", "store_panoramas"),
}
PARAMS_SECTIONS = ("projection", "retrieval", "localization")


def config_from_params(params: dict, default_backend: str = "xfeat") -> MethodConfig:
    """A map's MethodConfig from its ``params`` JSON: ``preset``, PARAMS_SHORTCUTS keys, nested sections."""
    params = dict(params or {})
    preset = params.pop("preset", None)
    if preset is not None and not isinstance(preset, str):
        raise MapParamsError(f"params.preset: expected a preset name, got {type(preset).__name__}")
    sections: dict[str, dict[str, Any]] = {"map": {"backend": default_backend}}
    for name in PARAMS_SECTIONS:
        nested = params.pop(name, None) or {}
        if not isinstance(nested, dict):
            raise MapParamsError(f"params.{name}: expected a JSON object, got {type(nested).__name__}")
        sections[name] = dict(nested)
    for key, value in params.items():
        if key not in PARAMS_SHORTCUTS:
            known = sorted([*PARAMS_SHORTCUTS, *PARAMS_SECTIONS, "preset"])
            raise MapParamsError(f"params: unknown key {key!r} (known: {known})")
        section, field = PARAMS_SHORTCUTS[key]
        sections[section][field] = value
    try:
        return resolve_config(preset, sections, prefix="params.")
    except ConfigOverrideError as exc:
        message = str(exc)
        for key, (section, field) in PARAMS_SHORTCUTS.items():  # name the key the caller sent
            if key in params:
                message = message.replace(f"params.{section}.{field}:", f"params.{key}:")
        raise MapParamsError(message) from None
