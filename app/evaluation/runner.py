"""The evaluation run (``evaluate_kitti``): cached map database, priors, query loop, tracking, odometry."""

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
from typing import Any

import numpy as np

from app.checksums import file_sha256
from app.config import (
    LocalizationConfig,
    MapBuildConfig,
    MapDatabaseConfig,
    MethodConfig,
    RetrievalConfig,
    parse_assignments,
    resolve_config,
)
from app.errors import ImageError, LidarRelocError
from app.evaluation.metrics import RECALL_KS, first_correct_rank, summarize, track_summary
from app.evaluation.records import QueryRecord, TopCandidate, rounded, score_result
from app.features import get_backend, resolve_model_dir
from app.features.runtime import MANIFEST_NAME
from app.geometry import invert_pose
from app.geometry import map_up_direction as up_direction
from app.io.kitti import KittiSequence, parse_frames
from app.io.types import PinholeCamera, PointCloud, scale_camera
from app.localization.multiframe import QueryFrame, own_pose, relocalize_frames
from app.localization.pipeline import Relocalizer
from app.mapdb import FORMAT_VERSION, MapDatabase, build_map_database, config_to_dict, resolve_backend
from app.projection.hec import face_focal_px
from app.retrieval.query import preprocess_query
from app.retrieval.retriever import Retriever
from app.retrieval.sequence import EarlierRanking
from app.retrieval.windows import camera_elevation_band_deg
from app.types import PosePrior

PACKAGE = Path(__file__).resolve().parents[1]  # app/
ODOMETRY_NOISE = (
    0.01,
    0.05,
)  # multi-frame queries: translation error per metre, rotation error (deg) per metre
TRACK_RADIUS_M, TRACK_HEADING_TOLERANCE_DEG = 3.0, 15.0
Log = Callable[[str], None]
RelocalizerFactory = Callable[..., Relocalizer]


@dataclass(frozen=True)
class EvaluationOptions:
    """A run's protocol (frames, camera, priors, tracking, cache) and method (preset plus overrides)."""

    map_frames: str = "0:51:2"
    query_frames: str = "1:51:2"
    camera: int = 2
    deskew: bool = False  # motion-compensate the map's scans (KITTI raw drives; app/io/deskew.py)
    prior_radius_m: float | None = None
    seed: int = 0
    retrieval_only: bool = False
    cache_dir: Path | None = None
    # XFeat's model: "general" (trained on generated towns; new maps' default), "bundled" / None (the
    # package's XFeat) or a model folder (resolve_model_dir). The map is built and queried with it; a
    # folder's manifest sha256 is part of the map cache key. The other backends have no model folder.
    model_dir: Path | str | None = "general"
    # Multi-frame queries (app/localization/multiframe.py): each query also uses the images of up to N-1
    # query frames before it, with relative poses from the ground truth plus wheel-odometry noise
    # (ODOMETRY_NOISE: 1 % of the distance, 0.5 deg per 10 m).
    frames_per_query: int = 1
    # Earlier frames keep the view traces of their own query (a streaming client's cache: its latency is
    # one frame's) instead of being retrieved and matched again under this query's prior.
    stream_frames: bool = False
    # Tracking: queries in order; after a localized answer the next query's prior is a pose guess
    # (PosePrior.pose, TRACK_RADIUS_M / TRACK_HEADING_TOLERANCE_DEG): that answer's pose, moved by the
    # wheel odometry since its frame (ODOMETRY_NOISE) when track_odometry; else the usual prior.
    track: bool = False
    track_odometry: bool = True
    # --track: the first query starts from its true pose (the track "initialised from a right pose") instead
    # of a global query; later lost tracks fall back to the usual prior.
    track_from_truth: bool = False
    # Gate calibration (app/calibration.py): the prior's centre exactly this far from the truth (a prior at
    # the wrong place), and query images from another sequence (another street: every answer is wrong).
    prior_offset_m: float | None = None
    query_sequence: Path | None = None
    # The method: a name of app.config.PRESETS, then "section.field=value" overrides on top (any section of
    # MethodConfig: map, projection, retrieval, localization, ...; e.g. "projection.hec=false").
    preset: str = "default"
    overrides: tuple[str, ...] = ()


def method_config(options: EvaluationOptions) -> MethodConfig:
    """The preset with the overrides on top (ConfigOverrideError naming a bad preset, section or field)."""
    return resolve_config(options.preset, parse_assignments(list(options.overrides)))


def default_cache_dir() -> Path:
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "lidar-reloc" / "evaluate"


def code_fingerprint() -> str:
    """Hash of the sources and model manifest that decide a map database's content (cache invalidation)."""
    paths = sorted(
        [*PACKAGE.glob("io/*.py"), *PACKAGE.glob("projection/*.py"), *PACKAGE.glob("features/*.py")]
        + [
            *PACKAGE.glob("retrieval/*.py"),
            PACKAGE / "mapdb.py",
            PACKAGE / "features/models/manifest.json",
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


WINDOW_FIELDS = ("window_hfov_deg", "window_elevation_deg")


def map_database_config(config: MethodConfig, camera: PinholeCamera) -> MapDatabaseConfig:
    """The map section, with retrieval windows sized for this camera.

    Other retrieval fields apply per query (retrieval_config): a retrieval ablation reuses the cached map."""
    projection = config.map.projection
    scaled = query_camera_for_retrieval(camera, projection.face_px, projection.hec)
    retrieval = RetrievalConfig(
        window_hfov_deg=float(np.degrees(scaled.horizontal_fov_rad)),
        window_elevation_deg=camera_elevation_band_deg(scaled),
    )
    return replace(config.map, retrieval=retrieval)


def retrieval_config(config: MethodConfig, db_config: MapDatabaseConfig) -> RetrievalConfig:
    """The retrieval section, with the map's camera-sized windows where the windows were left at defaults."""
    default = RetrievalConfig()
    sized = {
        name: getattr(db_config.retrieval, name)
        for name in WINDOW_FIELDS
        if getattr(config.retrieval, name) == getattr(default, name)
    }
    return replace(config.retrieval, **sized)


# ---- map (cached) ------------------------------------------------------------------------------------------
def _cached_cloud(sequence, frames: list[int], build: MapBuildConfig, cache: Path, log: Log) -> tuple:
    sources = sorted(PACKAGE.glob("io/*.py"))
    code = hashlib.sha256(b"".join(p.read_bytes() for p in sources)).hexdigest()[:16]
    payload: dict[str, Any] = {
        "root": str(sequence.root.resolve()),
        "frames": frames,
        "build": dataclasses.asdict(build),
        "code": code,
    }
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
    sequence,
    frames: list[int],
    config: MapDatabaseConfig,
    backend,
    cache: Path,
    log: Log,
    model_key: str | None = None,
    build: MapBuildConfig | None = None,
) -> tuple[MapDatabase, dict]:
    """The map database of these frames and settings, from the cache or built into it.

    ``model_key``: a non-bundled model's manifest sha256 (part of the cache key)."""
    build = build or MapBuildConfig()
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


# ---- priors and query images -------------------------------------------------------------------------------
def perturbed_prior(
    position: np.ndarray,
    radius_m: float,
    up: np.ndarray,
    rng: np.random.Generator,
    offset_m: float | None = None,
) -> PosePrior:
    """A prior around the truth, offset uniformly in a horizontal disc of radius_m, or by exactly offset_m."""
    helper = np.array([1.0, 0, 0]) if abs(up[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = np.cross(up, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    r = radius_m * np.sqrt(rng.uniform())
    r = r if offset_m is None else offset_m
    angle = rng.uniform(0, 2 * np.pi)
    return PosePrior(position=position + r * (np.cos(angle) * e1 + np.sin(angle) * e2), radius_m=radius_m)


def read_query_image(path: Path) -> np.ndarray:
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise ImageError("cannot read the query image", source=str(path))
    return image


# ---- the run ---------------------------------------------------------------------------------------------
def evaluate_kitti(
    root: str | Path,
    options: EvaluationOptions | None = None,
    log: Log | None = None,
    make_relocalizer: RelocalizerFactory | None = None,
) -> dict:
    """Run the evaluation; the report (metrics, settings, per-query records as dicts).

    ``make_relocalizer(db, backend, localization, retrieval)`` replaces the Relocalizer (research/)."""
    options = options or EvaluationOptions()
    config = method_config(options)  # a bad preset or override fails here, before any map is built
    if options.frames_per_query < 1:
        raise LidarRelocError(
            f"frames per query must be at least 1, got {options.frames_per_query}", source="frames_per_query"
        )
    backend_name = config.map.backend
    model_dir = options.model_dir if backend_name == "xfeat" or options.model_dir != "general" else None
    options = replace(options, model_dir=resolve_model_dir(model_dir))
    log = log or (lambda line: print(line, file=sys.stderr))
    sequence = KittiSequence(root, deskew=options.deskew)
    map_frames, query_frames = (
        list(parse_frames(options.map_frames)),
        list(parse_frames(options.query_frames)),
    )
    camera = sequence.camera_intrinsics(options.camera)
    queries = sequence if options.query_sequence is None else KittiSequence(options.query_sequence)
    backend, model_key = resolve_backend(backend_name), None
    if options.model_dir is not None:
        backend = get_backend(backend_name, model_dir=options.model_dir)
        model_key = file_sha256(Path(options.model_dir) / MANIFEST_NAME)
    db_config = map_database_config(config, camera)
    retrieval = retrieval_config(config, db_config)
    scratch = None
    if options.cache_dir is None:
        scratch = tempfile.TemporaryDirectory(prefix="lidar-reloc-eval-")
        cache = Path(scratch.name)
    else:
        cache = Path(options.cache_dir)
    try:
        db, db_info = open_map_database(
            sequence, map_frames, db_config, backend, cache, log, model_key, config.mapbuild
        )
        records, relocalizer = _run_queries(
            queries,
            db,
            backend,
            queries.camera_intrinsics(options.camera),
            query_frames,
            options,
            config.localization,
            retrieval,
            log,
            make_relocalizer or Relocalizer,
        )
    finally:
        if scratch is not None:
            scratch.cleanup()
    report = summarize(records, options.retrieval_only)
    cached = getattr(relocalizer, "map_features", None)
    if cached is not None:  # how often a query matched a map window an earlier query had extracted
        counts = {"capacity": cached.capacity, "hits": cached.hits, "misses": cached.misses}
        report["map_feature_cache"] = counts
    if options.track:
        report["track"] = track_summary(records)
    report["settings"] = {
        "sequence": str(Path(root)),
        "options": {
            k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(options).items()
        },
        "backend": backend.name,
        "map_database": {**db_info, "n_panoramas": db.n_panoramas, "n_points": int(db.manifest["n_points"])},
        "retrieval": dataclasses.asdict(retrieval),
        "localization": None if options.retrieval_only else dataclasses.asdict(config.localization),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
    }
    report["map_positions"] = np.asarray(db.panorama_poses[:, :3, 3]).round(3).tolist()
    report["up"] = up_direction(np.asarray(db.panorama_poses)).tolist()
    report["queries"] = [record.to_dict() for record in records]
    return report


def tracking_guess(
    last: tuple[np.ndarray, np.ndarray] | None,
    truth: np.ndarray,
    options: EvaluationOptions,
    rng: np.random.Generator,
) -> PosePrior | None:
    """The tracking prior from the last localized answer (its pose, its frame's true pose), or None."""
    if not options.track or last is None:
        return None
    answer, answer_truth = last
    guess = answer @ odometry_with_noise(answer_truth, truth, rng) if options.track_odometry else answer
    return PosePrior(guess[:3, 3].copy(), TRACK_RADIUS_M, None, TRACK_HEADING_TOLERANCE_DEG, pose=guess)


def initial_track(
    sequence, frames: list[int], options: EvaluationOptions
) -> tuple[np.ndarray, np.ndarray] | None:
    """--track's start: with --track-from-truth the first query's true pose, else None (a global query)."""
    if not (options.track and options.track_from_truth and frames):
        return None
    first = sequence.T_world_camera(frames[0], options.camera)
    return first, first


def _run_queries(
    sequence,
    db,
    backend,
    camera,
    frames,
    options: EvaluationOptions,
    localization: LocalizationConfig,
    retrieval: RetrievalConfig,
    log: Log,
    make_relocalizer: RelocalizerFactory,
) -> tuple[list[QueryRecord], Relocalizer | None]:
    retriever = Retriever(db, backend, retrieval)
    relocalizer = None
    if not options.retrieval_only:
        relocalizer = make_relocalizer(db, backend, localization, retrieval)
        retriever = relocalizer.retriever
    rng = np.random.default_rng(options.seed)
    odometry_rng = np.random.default_rng(options.seed + 1)  # its own stream: priors stay as without frames
    up = up_direction(np.asarray(db.panorama_poses))
    records = []
    streamed: dict[int, QueryFrame] = {}  # --stream-frames: each frame's image and traces from its own query
    last_answer = initial_track(sequence, frames, options)  # (T_map_camera, its frame's truth), for --track
    for number, frame in enumerate(frames, start=1):
        truth = sequence.T_world_camera(frame, options.camera)
        image = read_query_image(sequence.image_path(frame, options.camera))
        search_prior = None  # the query's usual prior; Recall@K is always measured with it
        if options.prior_radius_m:
            search_prior = perturbed_prior(
                truth[:3, 3], options.prior_radius_m, up, rng, options.prior_offset_m
            )
        prior = tracking_guess(last_answer, truth, options, odometry_rng) or search_prior
        answer = latency_ms = used_frames = ranked = sequence_rank = None
        sequence_fused = False
        earlier = frames[max(0, number - options.frames_per_query) : number - 1][::-1]
        if relocalizer is not None and options.stream_frames and options.frames_per_query > 1:
            odometry = [
                odometry_with_noise(truth, sequence.T_world_camera(f, options.camera), odometry_rng)
                for f in earlier
            ]
            rankings = [
                EarlierRanking(own, T)
                for own, T in zip((streamed[f].ranked for f in earlier), odometry, strict=True)
                if own
            ]
            tic = time.perf_counter()
            if rankings:
                result, found, trace = relocalizer.relocalize_detailed(image, camera, prior, earlier=rankings)
            else:  # (research relocalizers need not take ``earlier``)
                result, found, trace = relocalizer.relocalize_detailed(image, camera, prior)
            streamed[frame] = QueryFrame(
                image,
                camera,
                np.eye(4),
                trace.rounds[0] if trace.rounds else [],
                ranked=found.own_ranking if result.mode != "tracking" else None,
                own_pose=own_pose(result),
            )
            if result.mode != "tracking" and found.frame_ranked is not None:  # retrieval fused rankings
                sequence_fused = True
                sequence_rank = first_correct_rank(found.ranked, truth[:3, 3])
            if earlier:
                query_frames = [streamed[frame]] + [
                    replace(streamed[f], T_ref_camera=T) for f, T in zip(earlier, odometry, strict=True)
                ]
                result = relocalize_frames(relocalizer, query_frames, prior)
            latency_ms = round((time.perf_counter() - tic) * 1e3, 1)
            if number >= options.frames_per_query:  # the next query no longer needs the oldest
                streamed.pop(frames[number - options.frames_per_query], None)
            used_frames = [frame, *earlier]
            answer = score_result(result, truth)
        elif relocalizer is not None and earlier:
            query_frames = [QueryFrame(image, camera, np.eye(4))] + [
                QueryFrame(
                    read_query_image(sequence.image_path(f, options.camera)),
                    camera,
                    odometry_with_noise(truth, sequence.T_world_camera(f, options.camera), odometry_rng),
                )
                for f in earlier
            ]
            tic = time.perf_counter()
            result = relocalize_frames(relocalizer, query_frames, prior)
            latency_ms = round((time.perf_counter() - tic) * 1e3, 1)
            used_frames = [frame, *earlier]
            answer = score_result(result, truth)
        elif relocalizer is not None:
            tic = time.perf_counter()
            if hasattr(relocalizer, "relocalize_detailed"):
                result, found, _ = relocalizer.relocalize_detailed(image, camera, prior)
                ranked = (
                    found.ranked if retrieval.top_k >= max(RECALL_KS) and result.mode != "tracking" else None
                )
            else:
                result = relocalizer.relocalize(image, camera, prior)
            latency_ms = round((time.perf_counter() - tic) * 1e3, 1)
            answer = score_result(result, truth)
            last_answer = None
            if result.localized and result.T_map_camera is not None:
                last_answer = (result.T_map_camera, truth)
        if ranked is None:  # Recall@K needs the top-50 whatever K the pipeline uses
            query = preprocess_query(image, camera, face_px=db.face_px, hec=db.hec)
            ranked = retriever.retrieve(query, search_prior, top_k=max(RECALL_KS)).ranked
        record = QueryRecord(
            frame=frame,
            gt_position=rounded(truth[:3, 3]),
            prior_position=None if prior is None else rounded(prior.position),
            first_correct_rank=first_correct_rank(ranked, truth[:3, 3]),
            answer=answer,
            latency_ms=latency_ms,
            frames=used_frames,
            top1=TopCandidate.of(ranked, truth[:3, 3]),
            sequence_fused=sequence_fused,
            sequence_rank=sequence_rank,
        )
        records.append(record)
        log(_progress_line(number, len(frames), record))
    return records, relocalizer


def odometry_with_noise(
    T_world_ref: np.ndarray, T_world_camera: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """T_ref_camera as wheel odometry reports it: errors of ODOMETRY_NOISE (fraction, deg) x distance."""
    from scipy.spatial.transform import Rotation

    relative = invert_pose(T_world_ref) @ T_world_camera
    distance = float(np.linalg.norm(relative[:3, 3]))
    direction, axis = rng.normal(size=3), rng.normal(size=3)
    noisy = relative.copy()
    noisy[:3, 3] += ODOMETRY_NOISE[0] * distance * direction / np.linalg.norm(direction)
    turn = Rotation.from_rotvec(np.radians(ODOMETRY_NOISE[1] * distance) * axis / np.linalg.norm(axis))
    noisy[:3, :3] = turn.as_matrix() @ relative[:3, :3]
    return noisy


def _progress_line(number: int, total: int, record: QueryRecord) -> str:
    line = f"[{number}/{total}] frame {record.frame}: first correct rank {record.first_correct_rank}"
    answer = record.answer
    if answer is not None:
        line += f", {answer.status}"
        if answer.t_err_m is not None:
            line += f" {answer.t_err_m:.2f} m {answer.r_err_deg:.2f} deg"
        elif answer.reason:
            line += f" ({answer.reason})"
        line += f", {answer.inliers} inliers, {record.latency_ms:.0f} ms"
    return line
