"""``lidar-reloc evaluate``: relocalize a KITTI-odometry sequence's camera images in a map of its scans.

Builds (or reuses from the cache) the map database of the map frames, relocalizes every query frame's image
with the Relocalizer, and reports the method paper's metrics: Recall@K of the retrieval (a candidate is
correct when its projection position is < 5 m from the ground-truth camera position), the relocalization
recall RR at (0.5 m, 1 deg), (1 m, 3 deg), (3 m, 5 deg), position errors over the queries inside 3 m / 5 deg,
and the latency per query. ``--retrieval-only`` skips the fine stage (Recall@K only, cheap ablations).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import platform
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from app.config import (
    ConfigOverrideError,
    LocalizationConfig,
    MapBuildConfig,
    MapDatabaseConfig,
    ProjectionConfig,
    RetrievalConfig,
    override_config,
    parse_assignments,
)
from app.errors import ImageError, LidarRelocError
from app.geometry import invert_pose, pose_error
from app.geometry import map_up_direction as up_direction  # used here, and by the demo and benchmarks
from app.io.types import PinholeCamera, PointCloud, scale_camera
from app.localization.pipeline import Relocalizer
from app.mapdb import FORMAT_VERSION, MapDatabase, build_map_database, config_to_dict, resolve_backend
from app.projection.hec import face_focal_px
from app.retrieval.query import preprocess_query
from app.retrieval.retriever import Retriever
from app.retrieval.windows import camera_elevation_band_deg
from app.types import PosePrior

RECALL_KS = (1, 5, 10, 30, 50)
RECALL_RADIUS_M = 5.0
RR_THRESHOLDS = {"0.5m_1deg": (0.5, 1.0), "1m_3deg": (1.0, 3.0), "3m_5deg": (3.0, 5.0)}
ERROR_GATE = (3.0, 5.0)  # position-error statistics over the queries inside 3 m / 5 deg
ODOMETRY_NOISE = (0.01, 0.05)  # multi-frame queries: translation error per metre, rotation error (deg) per metre
Log = Callable[[str], None]
RelocalizerFactory = Callable[..., Relocalizer]


@dataclass(frozen=True)
class EvaluationOptions:
    """What to evaluate; the switches turn single components off for ablations."""

    map_frames: str = "0:51:2"
    query_frames: str = "1:51:2"
    camera: int = 2
    deskew: bool = False  # motion-compensate the map's scans (KITTI raw drives; app/io/deskew.py)
    backend: str = "xfeat"
    hec: bool = True
    equalization: bool = True
    clustering: bool = True
    two_stage: bool = True
    covisibility_filter: bool = True
    heading_vote: bool = True  # RetrievalConfig.heading_vote: the window a candidate faces, by match votes
    descriptor: str = "vlad"
    rerank: bool = False
    pca_dim: int = 0
    prior_radius_m: float | None = None
    seed: int = 0
    top_k: int = 50
    top_k_prime: int = 5
    retrieval_only: bool = False
    cache_dir: Path | None = None
    # Fine-stage knobs of LocalizationConfig (None: its default).
    stage1_upsample: float | None = None
    max_keypoints: int | None = None
    ransac_threshold_deg: float | None = None
    min_match_score: float | None = None  # LocalizationConfig.min_match_score
    stored_map_features: bool = False  # LocalizationConfig.stored_map_features
    # A learned backend's model folder (e.g. from `lidar-reloc train-features`); None: the bundled models.
    # The map is built and queried with it; its manifest's sha256 is part of the map cache key.
    # XFeat's model: "general" (trained on generated towns; new maps' default), "bundled" / None (the package's
    # XFeat) or a model folder (resolve_model_dir). The other backends have no model folder.
    model_dir: Path | str | None = "general"
    # Multi-frame queries (app/localization/multiframe.py): each query also uses the images of up to N-1
    # query frames before it, with relative poses from the ground truth plus wheel-odometry noise
    # (ODOMETRY_NOISE: 1 % of the distance, 0.5 deg per 10 m).
    frames_per_query: int = 1
    # Tracking (issue 15): queries in order; after a localized answer the next query's prior is a pose guess
    # (PosePrior.pose, TRACK_RADIUS_M / TRACK_HEADING_TOLERANCE_DEG): that answer's pose, moved by the
    # wheel odometry since its frame (ODOMETRY_NOISE) when track_odometry; else the usual prior.
    track: bool = False
    track_odometry: bool = True
    # --track: the first query starts from its true pose (the track "initialised from a right pose") instead
    # of a global query; later lost tracks fall back to the usual prior.
    track_from_truth: bool = False
    # "section.field=value" overrides of the fine stage ("localization.") and retrieval ("retrieval."),
    # applied after the switches above (app.config.override_config).
    overrides: tuple[str, ...] = ()
    # Gate calibration (app/calibration.py): the prior's centre exactly this far from the truth (a prior at
    # the wrong place), and query images from another sequence (another street: every answer is wrong).
    prior_offset_m: float | None = None
    query_sequence: Path | None = None



def default_cache_dir() -> Path:
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "lidar-reloc" / "evaluate"


def code_fingerprint() -> str:
    """Hash of the sources and model manifest that decide a map database's content (cache invalidation)."""
    package = Path(__file__).resolve().parent
    paths = sorted(
        [*package.glob("io/*.py"), *package.glob("projection/*.py"), *package.glob("features/*.py")]
        + [
            *package.glob("retrieval/*.py"),
            package / "mapdb.py",
            package / "features/models/manifest.json",
        ]
    )
    digest = hashlib.sha256()
    for path in paths:
        if path.is_file():
            digest.update(path.name.encode() + path.read_bytes())
    return digest.hexdigest()[:16]


def _key(payload: dict) -> str:
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[:16]


def query_camera_for_retrieval(camera: PinholeCamera, face_px: int, hec: bool) -> PinholeCamera:
    """The query camera after preprocess_query's resize (what the retrieval windows are sized for)."""
    scale = face_focal_px(face_px, hec) / camera.fy
    width, height = max(8, round(camera.width * scale)), max(8, round(camera.height * scale))
    return scale_camera(camera, width / camera.width, width, height)


def map_database_config(options: EvaluationOptions, camera: PinholeCamera) -> MapDatabaseConfig:
    """Map database settings: the projection ablations, the backend, and windows sized for this camera."""
    projection = ProjectionConfig(hec=options.hec, equalization=options.equalization)
    scaled = query_camera_for_retrieval(camera, projection.face_px, projection.hec)
    retrieval = RetrievalConfig(
        window_hfov_deg=float(np.degrees(scaled.horizontal_fov_rad)),
        window_elevation_deg=camera_elevation_band_deg(scaled),
    )
    return MapDatabaseConfig(projection=projection, retrieval=retrieval, backend=options.backend)


OVERRIDABLE_SECTIONS = ("localization", "retrieval")


def _overrides(options: EvaluationOptions, section: str) -> dict:
    sections = parse_assignments(list(options.overrides))
    unknown = sorted(set(sections) - set(OVERRIDABLE_SECTIONS))
    if unknown:
        raise ConfigOverrideError(f"--set: unknown section(s) {unknown} (known: {list(OVERRIDABLE_SECTIONS)})")
    return sections.get(section, {})


def retrieval_config(db_config: MapDatabaseConfig, options: EvaluationOptions) -> RetrievalConfig:
    return override_config(_retrieval_switches(db_config, options), _overrides(options, "retrieval"), "retrieval")


def _retrieval_switches(db_config: MapDatabaseConfig, options: EvaluationOptions) -> RetrievalConfig:
    return replace(
        db_config.retrieval,
        descriptor=options.descriptor,
        rerank=options.rerank,
        pca_dim=options.pca_dim,
        clustering=options.clustering,
        heading_vote=options.heading_vote,
        top_k=options.top_k,
        top_k_prime=options.top_k_prime,
    )


# ---- map (cached) ------------------------------------------------------------------------------------------
def _cached_cloud(sequence, frames: list[int], build: MapBuildConfig, cache: Path, log: Log) -> tuple:
    sources = sorted(Path(__file__).resolve().parent.glob("io/*.py"))
    code = hashlib.sha256(b"".join(p.read_bytes() for p in sources)).hexdigest()[:16]
    payload = {"root": str(sequence.root.resolve()), "frames": frames, "build": dataclasses.asdict(build),
               "code": code}
    if sequence.deskew:  # only then: the keys of compensated sequences stay as they were
        payload["deskew"] = True
    key = _key(payload)
    path = cache / f"cloud-{key}.npz"
    trajectory = sequence.lidar_trajectory(frames)
    if path.is_file():
        with np.load(path) as data:
            return PointCloud(data["xyz"], data["intensity"], source=str(data["source"])), trajectory, True
    tic = time.perf_counter()
    cloud, trajectory = sequence.build_map(frames, build)
    log(f"map cloud: {len(cloud)} points from {len(frames)} scans in {time.perf_counter() - tic:.1f} s")
    cache.mkdir(parents=True, exist_ok=True)
    staging = cache / f".cloud-{key}.{os.getpid()}.npz"
    np.savez(staging, xyz=cloud.xyz, intensity=cloud.intensity, source=np.array(cloud.source))
    os.replace(staging, path)
    return cloud, trajectory, False


def open_map_database(
    sequence, frames: list[int], config: MapDatabaseConfig, backend, cache: Path, log: Log,
    model_key: str | None = None,
) -> tuple[MapDatabase, dict]:
    """The map database of these frames and settings, from the cache or built into it (``model_key``: the
    sha256 of a non-bundled model folder's manifest, part of the cache key)."""
    build = MapBuildConfig()
    payload = {
        "root": str(sequence.root.resolve()),
        "frames": frames,
        "build": dataclasses.asdict(build),
        "db": config_to_dict(config),
        "format_version": FORMAT_VERSION,
        "code": code_fingerprint(),
    }
    if model_key is not None:  # only then: the bundled model's cache keys stay as they were
        payload["model"] = model_key
    if sequence.deskew:
        payload["deskew"] = True
    key = _key(payload)
    root = cache / f"mapdb-{key}"
    info = {"path": str(root), "cached": root.is_dir()}
    if root.is_dir():
        return MapDatabase.load(root, verify=False), info
    cloud, trajectory, cloud_cached = _cached_cloud(sequence, frames, build, cache, log)
    tic = time.perf_counter()
    last = [-1.0]

    def progress(stage: str, fraction: float) -> None:
        if stage != "panoramas" or fraction - last[0] >= 0.25 or fraction == 1.0:
            last[0] = fraction if stage == "panoramas" else last[0]
            log(f"  map database: {stage} {100 * fraction:.0f} %")

    db = build_map_database(cloud, trajectory, root, config, progress, backend=backend, overwrite=True)
    info.update(build_s=round(time.perf_counter() - tic, 1), cloud_cached=cloud_cached)
    log(f"map database: {db.n_panoramas} panoramas in {info['build_s']} s -> {root}")
    return db, info


# ---- per query -----------------------------------------------------------------------------------------------
def perturbed_prior(
    position: np.ndarray, radius_m: float, up: np.ndarray, rng: np.random.Generator,
    offset_m: float | None = None,
) -> PosePrior:
    """A prior around the truth: offset uniformly within a horizontal disc of radius_m (radius = radius_m),
    or by exactly offset_m in a random horizontal direction."""
    helper = np.array([1.0, 0, 0]) if abs(up[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = np.cross(up, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    r = radius_m * np.sqrt(rng.uniform())
    r = r if offset_m is None else offset_m
    angle = rng.uniform(0, 2 * np.pi)
    return PosePrior(position=position + r * (np.cos(angle) * e1 + np.sin(angle) * e2), radius_m=radius_m)


def first_correct_rank(ranked, truth: np.ndarray) -> int | None:
    """1-based rank of the first candidate within RECALL_RADIUS_M of the true position, None if none."""
    for rank, candidate in enumerate(ranked, start=1):
        if np.linalg.norm(np.asarray(candidate.position) - truth) < RECALL_RADIUS_M:
            return rank
    return None


def read_query_image(path: Path) -> np.ndarray:
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise ImageError("cannot read the query image", source=str(path))
    return image


def _rounded(value, digits: int = 4):
    if value is None:
        return None
    if isinstance(value, (list, tuple, np.ndarray)):
        return [round(float(v), digits) for v in value]
    return round(float(value), digits)


# ---- metrics -------------------------------------------------------------------------------------------------
def summarize(records: list[dict], retrieval_only: bool) -> dict:
    """The issue's metrics over per-query records (see evaluate_kitti for the record fields)."""
    n = len(records)
    ranks = [r["first_correct_rank"] for r in records]
    metrics: dict = {
        "n_queries": n,
        "recall_at_k": {
            str(k): (sum(1 for x in ranks if x is not None and x <= k) / n if n else 0.0) for k in RECALL_KS
        },
    }
    if retrieval_only:
        return metrics
    t = np.array([r["t_err_m"] if r["t_err_m"] is not None else np.inf for r in records])
    rot = np.array([r["r_err_deg"] if r["r_err_deg"] is not None else np.inf for r in records])
    metrics["n_localized"] = sum(1 for r in records if r["status"] == "localized")
    metrics["rr"] = {
        name: float(np.mean((t < tt) & (rot < rt))) if n else 0.0 for name, (tt, rt) in RR_THRESHOLDS.items()
    }
    inside = t[(t < ERROR_GATE[0]) & (rot < ERROR_GATE[1])]
    metrics["n_inside_3m_5deg"] = len(inside)
    has = len(inside) > 0
    metrics["rmse_m"] = float(np.sqrt(np.mean(inside**2))) if has else None
    metrics["mse_m2"] = float(np.mean(inside**2)) if has else None
    metrics["mae_m"] = float(np.mean(inside)) if has else None
    metrics["max_m"] = float(np.max(inside)) if has else None
    latencies = np.array([r["latency_ms"] for r in records])
    metrics["latency_ms"] = {
        "p50": float(np.percentile(latencies, 50)) if n else None,
        "p95": float(np.percentile(latencies, 95)) if n else None,
    }
    return metrics


def evaluate_kitti(
    root: str | Path, options: EvaluationOptions | None = None, log: Log | None = None,
    make_relocalizer: RelocalizerFactory | None = None,
) -> dict:
    """Run the evaluation; returns the report (metrics, settings, per-query records). ``make_relocalizer``
    (db, backend, localization config, retrieval config) replaces the Relocalizer (research/ plugs in there)."""
    from app.io.kitti import KittiSequence, parse_frames

    options = options or EvaluationOptions()
    from app.features import resolve_model_dir

    model_dir = options.model_dir if options.backend == "xfeat" or options.model_dir != "general" else None
    options = replace(options, model_dir=resolve_model_dir(model_dir))
    # A bad --set fails here, before any map is built.
    retrieval_config(MapDatabaseConfig(), options)
    _localization_config(options)
    if options.frames_per_query < 1:
        raise LidarRelocError(f"frames per query must be at least 1, got {options.frames_per_query}",
                              source="frames_per_query")
    log = log or (lambda line: print(line, file=sys.stderr))
    sequence = KittiSequence(root, deskew=options.deskew)
    map_frames, query_frames = (
        list(parse_frames(options.map_frames)),
        list(parse_frames(options.query_frames)),
    )
    camera = sequence.camera_intrinsics(options.camera)
    queries = sequence if options.query_sequence is None else KittiSequence(options.query_sequence)
    backend, model_key = resolve_backend(options.backend), None
    if options.model_dir is not None:
        from app.checksums import file_sha256
        from app.features import get_backend
        from app.features.runtime import MANIFEST_NAME

        backend = get_backend(options.backend, model_dir=options.model_dir)
        model_key = file_sha256(Path(options.model_dir) / MANIFEST_NAME)
    db_config = map_database_config(options, camera)
    scratch = None
    if options.cache_dir is None:
        scratch = tempfile.TemporaryDirectory(prefix="lidar-reloc-eval-")
        cache = Path(scratch.name)
    else:
        cache = Path(options.cache_dir)
    try:
        db, db_info = open_map_database(sequence, map_frames, db_config, backend, cache, log, model_key)
        records = _run_queries(queries, db, backend, queries.camera_intrinsics(options.camera), query_frames,
                               options, db_config, log, make_relocalizer or Relocalizer)
    finally:
        if scratch is not None:
            scratch.cleanup()
    report = summarize(records, options.retrieval_only)
    if options.track:
        report["track"] = track_summary(records)
    report["settings"] = {
        "sequence": str(Path(root)),
        "options": {
            k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(options).items()
        },
        "backend": backend.name,
        "map_database": {**db_info, "n_panoramas": db.n_panoramas, "n_points": int(db.manifest["n_points"])},
        "retrieval": dataclasses.asdict(retrieval_config(db_config, options)),
        "localization": None if options.retrieval_only else dataclasses.asdict(_localization_config(options)),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
    }
    report["map_positions"] = np.asarray(db.panorama_poses[:, :3, 3]).round(3).tolist()
    report["up"] = up_direction(np.asarray(db.panorama_poses)).tolist()
    report["queries"] = records
    return report


def _localization_config(options: EvaluationOptions) -> LocalizationConfig:
    knobs = {name: getattr(options, name) for name in ("stage1_upsample", "max_keypoints", "ransac_threshold_deg",
                                                       "min_match_score")
             if getattr(options, name) is not None}
    switched = replace(
        LocalizationConfig(),
        stored_map_features=options.stored_map_features,
        two_stage=options.two_stage,
        covisibility_filter=options.covisibility_filter,
        **knobs,
    )
    return override_config(switched, _overrides(options, "localization"), "localization")


TRACK_RADIUS_M, TRACK_HEADING_TOLERANCE_DEG = 3.0, 15.0


def tracking_guess(last: tuple[np.ndarray, np.ndarray] | None, truth: np.ndarray, options: EvaluationOptions,
                   rng: np.random.Generator) -> PosePrior | None:
    """The tracking prior of a query whose true pose is ``truth``, given the last localized answer (its pose,
    the true pose of its frame) or None (then no tracking prior)."""
    if not options.track or last is None:
        return None
    answer, answer_truth = last
    guess = answer @ odometry_with_noise(answer_truth, truth, rng) if options.track_odometry else answer
    return PosePrior(guess[:3, 3].copy(), TRACK_RADIUS_M, None, TRACK_HEADING_TOLERANCE_DEG, pose=guess)


def initial_track(sequence, frames: list[int], options: EvaluationOptions) -> tuple[np.ndarray, np.ndarray] | None:
    """What --track starts from: the first query's true pose as a localized answer with --track-from-truth
    (so its guess is exact), else nothing (the first query is global)."""
    if not (options.track and options.track_from_truth and frames):
        return None
    first = sequence.T_world_camera(frames[0], options.camera)
    return first, first


def track_summary(records: list[dict]) -> dict:
    """evaluate --track's figures: queries answered in tracking mode (localized: n_tracked; not: n_lost),
    their latency and their RR."""
    tracked = [r for r in records if r.get("mode") == "tracking"]
    metrics = summarize(tracked, retrieval_only=False) if tracked else None  # the same RR and latency figures
    return {
        "n_tracked": sum(1 for r in tracked if r["status"] == "localized"),
        "n_lost": sum(1 for r in tracked if r["status"] != "localized"),
        "latency_ms": metrics["latency_ms"] if metrics else {"p50": None, "p95": None},
        "rr": metrics["rr"] if metrics else dict.fromkeys(RR_THRESHOLDS),
    }


def _run_queries(sequence, db, backend, camera, frames, options, db_config, log,
                 make_relocalizer: RelocalizerFactory) -> list[dict]:
    config = retrieval_config(db_config, options)
    retriever = Retriever(db, backend, config)
    relocalizer = None
    if not options.retrieval_only:
        relocalizer = make_relocalizer(db, backend, _localization_config(options), config)
        retriever = relocalizer.retriever
    rng = np.random.default_rng(options.seed)
    odometry_rng = np.random.default_rng(options.seed + 1)  # its own stream: priors stay as without frames
    up = up_direction(np.asarray(db.panorama_poses))
    records = []
    last_answer = initial_track(sequence, frames, options)  # (T_map_camera, its frame's truth), for --track
    for number, frame in enumerate(frames, start=1):
        truth = sequence.T_world_camera(frame, options.camera)
        image = read_query_image(sequence.image_path(frame, options.camera))
        search_prior = None  # the query's usual prior; Recall@K is always measured with it
        if options.prior_radius_m:
            search_prior = perturbed_prior(truth[:3, 3], options.prior_radius_m, up, rng, options.prior_offset_m)
        prior = tracking_guess(last_answer, truth, options, odometry_rng) or search_prior
        record = {"frame": frame, "gt_position": _rounded(truth[:3, 3]), "prior_position": None}
        if prior is not None:
            record["prior_position"] = _rounded(prior.position)
        ranked = None
        earlier = frames[max(0, number - options.frames_per_query): number - 1][::-1]
        if relocalizer is not None and earlier:
            from app.localization.multiframe import QueryFrame, relocalize_frames

            query_frames = [QueryFrame(image, camera, np.eye(4))] + [
                QueryFrame(read_query_image(sequence.image_path(f, options.camera)), camera,
                           odometry_with_noise(truth, sequence.T_world_camera(f, options.camera), odometry_rng))
                for f in earlier]
            tic = time.perf_counter()
            result = relocalize_frames(relocalizer, query_frames, prior)
            record["latency_ms"] = round((time.perf_counter() - tic) * 1e3, 1)
            record["frames"] = [frame, *earlier]
            record.update(result_record_fields(result, truth))
        elif relocalizer is not None:
            tic = time.perf_counter()
            if hasattr(relocalizer, "relocalize_detailed"):
                result, retrieval, _ = relocalizer.relocalize_detailed(image, camera, prior)
                ranked = retrieval.ranked if options.top_k >= max(RECALL_KS) and result.mode != "tracking" else None
            else:
                result = relocalizer.relocalize(image, camera, prior)
            record["latency_ms"] = round((time.perf_counter() - tic) * 1e3, 1)
            record.update(result_record_fields(result, truth))
            last_answer = (result.T_map_camera, truth) if result.localized else None
        if ranked is None:  # Recall@K needs the top-50 whatever K the pipeline uses
            query = preprocess_query(image, camera, face_px=db.face_px, hec=db.hec)
            ranked = retriever.retrieve(query, search_prior, top_k=max(RECALL_KS)).ranked
        record["first_correct_rank"] = first_correct_rank(ranked, truth[:3, 3])
        record["top1_panorama"] = ranked[0].panorama_id if ranked else None
        record["top1_position"] = _rounded(ranked[0].position) if ranked else None
        record["top1_distance_m"] = (
            _rounded(np.linalg.norm(np.asarray(ranked[0].position) - truth[:3, 3])) if ranked else None
        )
        records.append(record)
        log(_progress_line(number, len(frames), record))
    return records


def odometry_with_noise(T_world_ref: np.ndarray, T_world_camera: np.ndarray,
                        rng: np.random.Generator) -> np.ndarray:
    """T_ref_camera as a wheel odometry would report it: the true relative pose with a translation error of
    ODOMETRY_NOISE[0] x distance and a rotation error of ODOMETRY_NOISE[1] deg x distance, random directions."""
    from scipy.spatial.transform import Rotation

    relative = invert_pose(T_world_ref) @ T_world_camera
    distance = float(np.linalg.norm(relative[:3, 3]))
    direction, axis = rng.normal(size=3), rng.normal(size=3)
    noisy = relative.copy()
    noisy[:3, 3] += ODOMETRY_NOISE[0] * distance * direction / np.linalg.norm(direction)
    turn = Rotation.from_rotvec(np.radians(ODOMETRY_NOISE[1] * distance) * axis / np.linalg.norm(axis))
    noisy[:3, :3] = turn.as_matrix() @ relative[:3, :3]
    return noisy


def result_record_fields(result, truth: np.ndarray) -> dict:
    """The per-query record fields of a RelocalizationResult scored against the true T_map_camera (evaluate
    and the synthetic demo write the same records)."""
    fields = {
        "status": result.status.value,
        "mode": result.mode,
        "reason": result.reason.value if result.reason is not None else None,
        "inliers": int(result.inliers),
        "n_correspondences": int(result.n_correspondences),
        "inlier_ratio": _rounded(result.inlier_ratio),
        "confidence": _rounded(result.confidence),
        "reprojection_error_px": _rounded(result.reprojection_error_px),
        "candidates": [int(c.panorama_id) for c in result.candidates],
        "timings_ms": {k: round(float(v), 1) for k, v in result.timings_ms.items()},
        "t_err_m": None,
        "r_err_deg": None,
        "est_position": None,
    }
    if result.localized and result.T_map_camera is not None:
        t_err, r_err = pose_error(result.T_map_camera, truth)
        fields.update(
            t_err_m=_rounded(t_err),
            r_err_deg=_rounded(r_err),
            est_position=_rounded(result.T_map_camera[:3, 3]),
        )
    return fields


def _progress_line(number: int, total: int, record: dict) -> str:
    line = f"[{number}/{total}] frame {record['frame']}: first correct rank {record['first_correct_rank']}"
    if "status" in record:
        line += f", {record['status']}"
        if record["t_err_m"] is not None:
            line += f" {record['t_err_m']:.2f} m {record['r_err_deg']:.2f} deg"
        elif record["reason"]:
            line += f" ({record['reason']})"
        line += f", {record['inliers']} inliers, {record['latency_ms']:.0f} ms"
    return line


# ---- output ----------------------------------------------------------------------------------------------
def _fmt(value, spec: str = ".3f") -> str:
    return "-" if value is None else format(value, spec)


def format_table(report: dict) -> str:
    """The report as a readable text table (summary first, then one row per query)."""
    s = report["settings"]
    o = s["options"]
    prior = f"{o['prior_radius_m']:g} m" if o["prior_radius_m"] else "none"
    lines = [
        (
            f"sequence {s['sequence']}: map frames {o['map_frames']} ({s['map_database']['n_panoramas']} "
            f"panoramas), queries {o['query_frames']} camera {o['camera']}, backend {s['backend']}, prior {prior}"
        ),
        (
            f"descriptor {o['descriptor']}{' + rerank' if o['rerank'] else ''}"
            f"{' + pca ' + str(o['pca_dim']) if o.get('pca_dim') else ''}, hec {o['hec']}, equalization "
            f"{o['equalization']}, heading vote {o.get('heading_vote')}, clustering {o['clustering']}, two-stage "
            f"{o['two_stage']}, covisibility filter {o['covisibility_filter']}"
            + "".join(f", {name} {o[name]}" for name in ("stage1_upsample", "max_keypoints", "ransac_threshold_deg",
                                                           "min_match_score")
                      if o.get(name) is not None)
            + (f", model {o['model_dir']}" if o.get("model_dir") else "")
            + (", stored map features" if o.get("stored_map_features") else "")
        ),
        "",
        "Recall@K (< 5 m)   " + "  ".join(f"K={k:<4}" for k in RECALL_KS),
        "                   " + "  ".join(f"{report['recall_at_k'][str(k)]:<6.3f}" for k in RECALL_KS),
    ]
    if "rr" in report:
        rr = report["rr"]
        lines += [
            "",
            f"queries {report['n_queries']}, localized {report['n_localized']}, inside 3 m/5 deg {report['n_inside_3m_5deg']}",
            "RR  " + "  ".join(f"{name}: {value:.3f}" for name, value in rr.items()),
            (
                f"errors inside 3 m/5 deg: rmse {_fmt(report['rmse_m'])} m, mse {_fmt(report['mse_m2'])} m^2, "
                f"mae {_fmt(report['mae_m'])} m, max {_fmt(report['max_m'])} m"
            ),
            (
                f"latency per query: p50 {_fmt(report['latency_ms']['p50'], '.0f')} ms, "
                f"p95 {_fmt(report['latency_ms']['p95'], '.0f')} ms"
            ),
        ]
        if "track" in report:
            track = report["track"]
            lines.append(
                f"tracking: {track['n_tracked']} tracked, {track['n_lost']} lost, latency p50 "
                f"{_fmt(track['latency_ms']['p50'], '.0f')} ms, p95 {_fmt(track['latency_ms']['p95'], '.0f')} ms, RR "
                + "  ".join(f"{name}: {_fmt(value)}" for name, value in track["rr"].items())
            )
        lines += [
            "",
            (
                f"{'frame':>5} {'rank':>4} {'status':<14} {'reason':<16} {'t_err m':>8} {'r_err deg':>9} "
                f"{'inliers':>7} {'corr':>5} {'ms':>6}"
            ),
        ]
        for r in report["queries"]:
            lines.append(
                f"{r['frame']:>5} {_fmt(r['first_correct_rank'], 'd'):>4} {r['status']:<14} {r['reason'] or '':<16} "
                f"{_fmt(r['t_err_m'], '.2f'):>8} {_fmt(r['r_err_deg'], '.2f'):>9} {r['inliers']:>7} "
                f"{r['n_correspondences']:>5} {r['latency_ms']:>6.0f}"
                + (" tracked" if r.get("mode") == "tracking" else "")
            )
    return "\n".join(lines)


def plot_positions(report: dict, path: Path) -> Path:
    """Top view of ground-truth vs estimated camera positions (and the panoramas) as a PNG."""
    import matplotlib.pyplot as plt

    figure = trajectory_figure(report)
    figure.savefig(path, dpi=120)
    plt.close(figure)
    return path


def trajectory_figure(report: dict):
    """The top-view figure of plot_positions: panoramas, ground truth labelled with the query frame, estimates
    (green inside the gate, red outside) and the queries that were not localized."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    up = np.asarray(report["up"])
    panoramas = np.asarray(report["map_positions"])
    # Axes of the top view: the map's first-to-last panorama direction and its left, both horizontal.
    forward = panoramas[-1] - panoramas[0] if len(panoramas) > 1 else np.zeros(3)
    forward = forward - up * (forward @ up)
    if np.linalg.norm(forward) < 1e-9:
        forward = np.cross(up, [0.0, 0.0, 1.0]) if abs(up[2]) < 0.9 else np.cross(up, [1.0, 0.0, 0.0])
    forward = forward / np.linalg.norm(forward)
    left = np.cross(up, forward)
    basis = np.stack([forward, left])

    def top(points) -> np.ndarray:
        return np.asarray(points, np.float64).reshape(-1, 3) @ basis.T

    figure, axes = plt.subplots(figsize=(10, 4.5))
    axes.scatter(*top(panoramas).T, s=8, c="0.7", label="map panoramas")
    queries = report["queries"]
    truth = top([q["gt_position"] for q in queries])
    axes.scatter(*truth.T, s=28, facecolors="none", edgecolors="tab:blue", label="ground truth")
    every = max(1, len(queries) // 40)  # at most ~40 frame labels
    for k, (q, (x, y)) in enumerate(zip(queries, truth, strict=True)):
        if k % every == 0:
            axes.annotate(str(q["frame"]), (x, y), xytext=(3, 3), textcoords="offset points", fontsize=6,
                          color="tab:blue")
    retrieval_only = "rr" not in report
    key = "top1_position" if retrieval_only else "est_position"
    estimated = [q for q in queries if q.get(key) is not None]
    for q in estimated:
        gt, est = top(q["gt_position"])[0], top(q[key])[0]
        if retrieval_only:
            good = np.linalg.norm(np.subtract(q[key], q["gt_position"])) < RECALL_RADIUS_M
        else:
            good = q["t_err_m"] < ERROR_GATE[0] and q["r_err_deg"] < ERROR_GATE[1]
        axes.plot([gt[0], est[0]], [gt[1], est[1]], color="tab:green" if good else "tab:red", lw=0.8)
        axes.scatter(*est, marker="x", s=24, color="tab:green" if good else "tab:red")
    what = "top-1 panorama" if retrieval_only else "estimate"
    limit = "< 5 m" if retrieval_only else "inside 3 m / 5 deg"
    axes.scatter([], [], marker="x", color="tab:green", label=f"{what} {limit}")
    axes.scatter([], [], marker="x", color="tab:red", label=f"{what} outside")
    missing = [q for q in queries if q.get(key) is None]
    if missing:
        axes.scatter(*top([q["gt_position"] for q in missing]).T, s=28, marker="o", color="tab:orange",
                     label="not localized" if not retrieval_only else "no panorama retrieved")
    axes.set_xlabel("along the map's first-to-last panorama direction (m)")
    axes.set_ylabel("left (m)")
    axes.set_aspect("equal", adjustable="datalim")
    name = Path(report["settings"]["sequence"]).name
    if retrieval_only:
        title = f"{name}: retrieval only, Recall@1 {report['recall_at_k']['1']:.2f} (top-1 panorama < 5 m)"
    else:
        title = f"{name}: {len(estimated)}/{report['n_queries']} localized, RR 1m/3deg {report['rr']['1m_3deg']:.2f}"
    axes.set_title(title)
    axes.legend(loc="best", fontsize=8)
    figure.tight_layout()
    return figure


def _to_json(value):
    if isinstance(value, dict):
        return {k: _to_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_to_json(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def write_report(report: dict, json_path: Path) -> tuple[Path, Path]:
    """Write the JSON report and the position plot next to it (same name, .png)."""
    json_path = Path(json_path)
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(_to_json(report), indent=2))
    return json_path, plot_positions(report, json_path.with_suffix(".png"))


# ---- CLI ----------------------------------------------------------------------------------------------------
def _opt(kind, *names: str, help_text: str):
    # A bool option is a flag (--no-hec, no value): metavar "" keeps typer's rich help from showing "<bool>".
    flag = {"metavar": ""} if kind is bool else {}
    return Annotated[kind, typer.Option(*names, help=help_text, **flag)]


def evaluate_command(
    directory: Annotated[Path, typer.Argument(help="KITTI-odometry-layout sequence directory.")],
    map_frames: _opt(str, help_text="Frames whose scans build the map (start:stop:step).") = "0:51:2",
    query_frames: _opt(str, help_text="Frames whose images are the queries.") = "1:51:2",
    camera: _opt(int, help_text="Camera index k of image_k/ and P_k.") = 2,
    deskew: _opt(bool, "--deskew", help_text="Motion-compensate the map's scans (KITTI raw drives; never for "
                                             "odometry releases, which are compensated).") = False,
    json_out: _opt(Path | None, "--json", help_text="Write the report here (and the plot as .png).") = None,
    backend: _opt(str, help_text="Feature backend: xfeat (default), aliked, sift, orb.") = "xfeat",
    no_hec: _opt(bool, "--no-hec", help_text="Plain perspective cube faces instead of HEC.") = False,
    no_equalization: _opt(bool, "--no-equalization", help_text="No map intensity equalization.") = False,
    no_clustering: _opt(bool, "--no-clustering", help_text="Top-K' by similarity, no DBSCAN.") = False,
    single_stage: _opt(bool, "--single-stage", help_text="One matching stage, no crops.") = False,
    no_covisibility_filter: _opt(
        bool, "--no-covisibility-filter", help_text="Keep all lifted matches."
    ) = False,
    no_heading_vote: _opt(
        bool, "--no-heading-vote", help_text="Each candidate's best-descriptor window, no heading voting."
    ) = False,
    descriptor: _opt(str, help_text="Global descriptor: vlad or mean.") = "vlad",
    rerank: _opt(bool, "--rerank", help_text="Re-rank the top-K by mutual-NN matches.") = False,
    pca_dim: _opt(int, help_text="PCA-whiten the global descriptors to this many dimensions (0: off).") = 0,
    prior_radius: _opt(float | None, "--prior-radius", help_text="Prior: truth + offset within R m.") = None,
    seed: _opt(int, help_text="Seed of the prior offsets.") = 0,
    top_k: _opt(int, help_text="K retrieved candidates.") = 50,
    top_k_prime: _opt(int, help_text="K' candidates kept for the fine stage.") = 5,
    retrieval_only: _opt(bool, "--retrieval-only", help_text="Recall@K only, no fine stage.") = False,
    stage1_upsample: _opt(
        float | None, help_text="Stage-1 matching at the working resolution times this (default: aliked 2, others 1)."
    ) = None,
    max_keypoints: _opt(int | None, help_text="Stage-1 keypoints per image (default 1024).") = None,
    ransac_threshold_deg: _opt(
        float | None, help_text="PnP RANSAC inlier threshold as an angle (default 0.5)."
    ) = None,
    min_match_score: _opt(
        float | None, help_text="Drop fine-stage matches scored below this (default: keep all the matcher returns)."
    ) = None,
    cache_dir: _opt(
        Path | None, help_text="Cache of map clouds and databases (default ~/.cache/...)."
    ) = None,
    model_dir: _opt(
        str, help_text="XFeat's model: general (trained on generated towns, the default of new maps), bundled "
                       "(the package's XFeat), or a model folder (e.g. from train-features)."
    ) = "general",
    stored_map_features: _opt(
        bool, "--stored-map-features", help_text="Stage 1 against the map database's stored per-face features "
                                                 "(no feature extraction on the windows per query)."
    ) = False,
    frames_per_query: _opt(
        int, help_text="Multi-frame queries: each query also uses up to N-1 earlier query frames, relative poses "
                       "from the ground truth with wheel-odometry noise (1 %, 0.5 deg per 10 m)."
    ) = 1,
    set_: _opt(
        list[str] | None, "--set", help_text="Override a setting: localization.FIELD=VALUE or retrieval.FIELD=VALUE "
                                             "(repeatable; any field of LocalizationConfig / RetrievalConfig)."
    ) = None,
    track: _opt(
        bool, "--track", help_text="Tracking: after a localized answer, the next query's prior is that pose moved by "
                                   "the wheel odometry (3 m / 15 deg; no global retrieval); else the usual prior."
    ) = False,
    track_without_odometry: _opt(
        bool, "--track-without-odometry", help_text="--track with the last answer's pose itself as the guess."
    ) = False,
    track_from_truth: _opt(
        bool, "--track-from-truth", help_text="--track starting from the first query's true pose (a track "
                                              "initialised from a right pose) instead of a global query."
    ) = False,
    no_cache: _opt(bool, "--no-cache", help_text="Build into a temporary directory.") = False,
) -> None:
    """Relocalize a KITTI sequence's images in a map of its scans and report Recall@K, RR, errors."""
    options = EvaluationOptions(
        map_frames=map_frames,
        query_frames=query_frames,
        camera=camera,
        deskew=deskew,
        backend=backend,
        hec=not no_hec,
        equalization=not no_equalization,
        clustering=not no_clustering,
        two_stage=not single_stage,
        covisibility_filter=not no_covisibility_filter,
        heading_vote=not no_heading_vote,
        descriptor=descriptor,
        rerank=rerank,
        pca_dim=pca_dim,
        prior_radius_m=prior_radius,
        seed=seed,
        top_k=top_k,
        top_k_prime=top_k_prime,
        retrieval_only=retrieval_only,
        stage1_upsample=stage1_upsample,
        max_keypoints=max_keypoints,
        ransac_threshold_deg=ransac_threshold_deg,
        min_match_score=min_match_score,
        model_dir=model_dir,
        stored_map_features=stored_map_features,
        frames_per_query=frames_per_query,
        track=track or track_without_odometry or track_from_truth,
        track_odometry=not track_without_odometry,
        track_from_truth=track_from_truth,
        overrides=tuple(set_ or ()),
        cache_dir=None if no_cache else (cache_dir or default_cache_dir()),
    )
    try:
        report = evaluate_kitti(directory, options, log=lambda line: typer.echo(line, err=True))
    except (ConfigOverrideError, LidarRelocError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from exc
    typer.echo(format_table(report))
    if json_out is not None:
        json_path, png_path = write_report(report, json_out)
        typer.echo(f"wrote {json_path} and {png_path}")
    if options.cache_dir is not None:
        typer.echo(cache_line(Path(options.cache_dir)), err=True)


def cache_line(cache: Path) -> str:
    """Where evaluate's cache of map clouds and databases is and how large it is (it grows with every new
    setting: delete the folder, or run with --no-cache, to reclaim it)."""
    size = sum(f.stat().st_size for f in cache.rglob("*") if f.is_file()) if cache.is_dir() else 0
    shown = f"{size / 2**30:.1f} GiB" if size >= 2**30 else f"{size / 2**20:.0f} MiB"
    return f"cache: {cache} holds {shown} of map clouds and databases (delete it to reclaim; --no-cache)"


def register(app: typer.Typer) -> None:
    """Add ``evaluate`` to the typer app."""
    app.command("evaluate")(evaluate_command)
