"""What the service does for each route: plain functions over the Service and parsed inputs (no FastAPI)."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, BinaryIO

import numpy as np
from fastapi import UploadFile
from scipy.spatial.transform import Rotation
from starlette.concurrency import run_in_threadpool

from app.api.errors import ApiError
from app.api.models import (
    CameraIn,
    PriorIn,
    RelocalizeOptions,
    StreamIn,
    StreamOut,
    Thresholds,
    ViewMatchesOut,
)
from app.api.service import Service
from app.api.streams import StreamedFrame
from app.api.uploads import (
    CLOUD_SUFFIXES,
    TRAJECTORY_SUFFIXES,
    check_camera_fits_image,
    check_image_header,
    check_working_size,
    copy_limited,
    decode_image,
    remove_tree,
    upload_suffix,
)
from app.errors import MapDatabaseError, PointCloudError, TrajectoryError
from app.geometry import horizontal_basis, map_up_direction
from app.io.pointcloud import point_cloud_extent
from app.io.trajectory import check_trajectory_fits_extent, read_trajectory
from app.localization.multiframe import QueryFrame, compact_traces, join_kept_frames, own_pose
from app.localization.pipeline import view_inliers
from app.projection.hec import N_FACES
from app.retrieval.sequence import EarlierRanking
from app.storage.db import JobRow, MapRow, MapStatus
from app.storage.jobs import (
    ADAPTATION_DIR,
    UPLOAD_DIR,
    AdaptationRequest,
    IngestRequest,
    MapParamsError,
    localization_config_from_params,
    map_config_from_params,
)
from app.storage.mapstore import put_files
from app.storage.repository import MapBusy, NotFound, new_id

if TYPE_CHECKING:
    from app.config import AdaptationConfig, MapDatabaseConfig
    from app.localization.pipeline import Relocalizer, ViewTrace
    from app.types import RelocalizationResult


# --- maps --------------------------------------------------------------------------------------------------
def map_or_404(service: Service, map_id: str) -> MapRow:
    row = service.repository.get_map(map_id)
    if row is None:
        raise _map_not_found(map_id)
    return row


def ready_map(service: Service, map_id: str) -> MapRow:
    """The map, if it is ready (404 unknown, 503 damaged on disk, 409 ingesting or failed)."""
    row = map_or_404(service, map_id)
    if (
        row.status == MapStatus.damaged.value
    ):  # a file changed on disk since it was ready (Service.recheck_maps)
        raise ApiError(503, "map_unavailable", row.message or f"map {map_id}: damaged on disk")
    if row.status != MapStatus.ready.value:
        detail = f" ({row.message})" if row.message else ""
        raise ApiError(409, "map_not_ready", f"map {map_id}: status is {row.status}{detail}")
    return row


def latest_job_id(service: Service, map_id: str) -> str | None:
    job = service.repository.latest_job_for_map(map_id)
    return None if job is None else job.id


def list_maps(service: Service) -> list[tuple[MapRow, str | None]]:
    return [(row, latest_job_id(service, row.id)) for row in service.repository.list_maps()]


def _map_config(params: dict, default_backend: str) -> MapDatabaseConfig:
    """The map settings of an upload's params (422 invalid_params)."""
    try:
        return map_config_from_params(params, default_backend)
    except MapParamsError as exc:
        raise ApiError(422, "invalid_params", str(exc)) from None


async def create_map(
    service: Service, name: str, params: dict, cloud: UploadFile, trajectory: UploadFile
) -> tuple[str, str]:
    """Check and stage the upload, record the map and queue its ingest: (map id, job id).

    A failed step leaves nothing on disk."""
    settings = service.settings
    config = _map_config(params, settings.backend)
    cloud_suffix = upload_suffix(cloud.filename, CLOUD_SUFFIXES, "cloud", "invalid_point_cloud")
    upload_suffix(trajectory.filename, TRAJECTORY_SUFFIXES, "trajectory", "invalid_trajectory")
    map_id = new_id()
    upload_dir = service.worker.upload_dir(map_id)
    cloud_path, trajectory_path = upload_dir / f"cloud{cloud_suffix}", upload_dir / "trajectory.txt"
    try:
        upload_dir.mkdir(parents=True)
        await run_in_threadpool(copy_limited, cloud.file, cloud_path, settings.max_cloud_bytes, "cloud")
        await run_in_threadpool(
            copy_limited, trajectory.file, trajectory_path, settings.max_trajectory_bytes, "trajectory"
        )
        await run_in_threadpool(check_trajectory, trajectory_path, cloud_path)
        # In the store before the job exists: a worker on another host reads the upload from there.
        await run_in_threadpool(
            put_files,
            service.map_store,
            map_id,
            upload_dir.parent,
            [f"{UPLOAD_DIR}/{cloud_path.name}", f"{UPLOAD_DIR}/{trajectory_path.name}"],
        )
        _, job = await run_in_threadpool(
            service.repository.create_map_with_job, name, config.backend, params, map_id
        )
    except BaseException:
        remove_tree(upload_dir.parent)
        service.worker.delete_stored(map_id)
        raise
    service.submit_job(IngestRequest(job.id, map_id, cloud_path, trajectory_path, params, settings.backend))
    if service.jobs_elsewhere:  # a worker on another host reads the stored copy, not this one
        remove_tree(upload_dir)
    return map_id, job.id


def check_trajectory(path: Path, cloud_path: Path) -> None:
    """Check the trajectory against the cloud's extent: a wrong frame or unit is a 422, not a failed job."""
    try:
        trajectory = read_trajectory(path)
        low, high = point_cloud_extent(cloud_path)
        check_trajectory_fits_extent(trajectory, low, high, cloud_source="cloud")
    except TrajectoryError as exc:
        raise TrajectoryError(str(exc).replace(str(path), "trajectory")) from None
    except PointCloudError as exc:
        raise PointCloudError(str(exc).replace(str(cloud_path), "cloud")) from None


def update_map_settings(service: Service, map_id: str, localization: dict) -> MapRow:
    """Replace a map's fine-stage settings (409 ingesting, 422 invalid); its next request reloads it."""
    row = map_or_404(service, map_id)
    if row.status == MapStatus.ingesting.value:
        raise ApiError(409, "map_not_ready", f"map {map_id}: status is {row.status}")
    params = {**row.params, "localization": localization}
    try:
        localization_config_from_params(params)
    except MapParamsError as exc:
        raise ApiError(422, "invalid_params", str(exc)) from None
    with service.registry.exclusive(map_id):  # reloaded with the new settings on its next request
        return service.repository.set_map_params(map_id, params)


def delete_map(service: Service, map_id: str) -> None:
    """Rows first, files second: a crash in between leaves an unclaimed directory, removed at start-up."""
    row = map_or_404(service, map_id)
    if row.status == MapStatus.ingesting.value:
        raise ApiError(
            409, "map_busy", f"map {map_id}: its ingest job is still running; delete it afterwards"
        )
    _refuse_if_busy(service, map_id)
    service.registry.evict(map_id)
    service.streams.drop_map(map_id)
    try:
        service.repository.delete_map(map_id)
    except NotFound:
        raise _map_not_found(map_id) from None
    remove_tree(service.worker.map_dir(map_id))
    service.worker.delete_stored(map_id)


def _refuse_if_busy(service: Service, map_id: str) -> None:
    running = service.repository.unfinished_job_for_map(map_id)
    if running is not None:
        raise ApiError(
            409, "map_busy", f"map {map_id}: its {running.kind} job {running.id} is still {running.state}"
        )


def _map_not_found(map_id: str) -> ApiError:
    return ApiError(404, "map_not_found", f"map {map_id}: no such map")


# --- adaptation --------------------------------------------------------------------------------------------
def adaptable_map(service: Service, map_id: str) -> MapRow:
    """The map, if it can be adapted now (501 not installed, 422 not xfeat, 409 busy). An API-only replica
    cannot see the workers' installation: a worker without torch fails the job with the reason."""
    row = ready_map(service, map_id)
    unavailable = None if service.settings.no_worker else service.worker.adaptation_unavailable()
    if unavailable is not None:
        raise ApiError(501, "adaptation_unavailable", unavailable)
    if row.backend != "xfeat":
        raise ApiError(
            422,
            "invalid_request",
            f"map {map_id} uses the {row.backend} backend; "
            "adaptation fine-tunes XFeat (maps built with xfeat)",
        )
    _refuse_if_busy(service, map_id)
    return row


async def adapt_map(
    service: Service,
    row: MapRow,
    images: Sequence[UploadFile],
    poses: BinaryIO,
    camera: CameraIn,
    config: AdaptationConfig,
    priors: BinaryIO | None = None,
) -> str:
    """Stage the checked images and poses (and priors), record the adaptation job and queue it: its id.

    A failed step leaves nothing on disk."""
    settings, map_id = service.settings, row.id
    if len(images) > settings.max_adaptation_images:
        raise ApiError(
            413,
            "payload_too_large",
            f"images: {len(images)} exceeds the limit of {settings.max_adaptation_images}",
        )
    staging = service.worker.map_dir(map_id) / ADAPTATION_DIR / f".upload-{new_id()}"
    try:
        (staging / "images").mkdir(parents=True)
        image_paths = [
            await _save_adaptation_image(service, camera, k, part, staging) for k, part in enumerate(images)
        ]
        poses_path = staging / "poses.txt"
        await run_in_threadpool(copy_limited, poses, poses_path, settings.max_trajectory_bytes, "poses")
        odometry = config.poses == "odometry"
        pose_array = await run_in_threadpool(
            _read_camera_poses, service, row, poses_path, len(image_paths), not odometry
        )
        prior_array = None
        if priors is not None:
            if not odometry:
                raise ApiError(
                    422,
                    "invalid_request",
                    'priors: only a self-labelled adaptation (params poses "odometry") takes priors',
                )
            priors_path = staging / "priors.txt"
            await run_in_threadpool(
                copy_limited, priors, priors_path, settings.max_trajectory_bytes, "priors"
            )
            prior_array = await run_in_threadpool(
                _read_prior_positions, service, row, priors_path, len(image_paths)
            )
        try:
            job = await run_in_threadpool(service.repository.create_adaptation_job, map_id)
        except MapBusy as exc:
            raise ApiError(409, "map_busy", str(exc)) from None
        except NotFound:  # deleted while its images were uploading
            raise _map_not_found(map_id) from None
        work_dir = service.worker.adaptation_dir(map_id, job.id)
        staging.rename(work_dir)
    except BaseException:
        remove_tree(staging)
        raise
    image_names = tuple(work_dir / "images" / p.name for p in image_paths)
    try:  # in the store before the job is queued: a worker on another host reads the images from there
        await run_in_threadpool(
            put_files,
            service.map_store,
            map_id,
            service.worker.map_dir(map_id),
            [p.relative_to(service.worker.map_dir(map_id)).as_posix() for p in image_names],
        )
    except BaseException as exc:
        remove_tree(work_dir)
        service.worker.delete_stored(map_id, f"files/{ADAPTATION_DIR}/{job.id}/")
        await run_in_threadpool(service.repository.fail_job, job.id, f"the upload could not be stored: {exc}")
        raise
    service.submit_job(
        AdaptationRequest(
            job.id, map_id, work_dir, image_names, pose_array, camera.to_camera(), config, prior_array
        )
    )
    if service.jobs_elsewhere:  # a worker on another host reads the stored copy, not this one
        remove_tree(work_dir)
    return job.id


async def _save_adaptation_image(
    service: Service, camera: CameraIn, k: int, part: UploadFile, staging: Path
) -> Path:
    """Check one uploaded image's header against the camera (422/413 naming it), then stage it."""
    settings = service.settings
    name = f"images[{k}] ({part.filename or 'unnamed'})"
    data = await part.read(settings.max_image_bytes + 1)
    try:
        width, height = check_image_header(data, settings.max_image_bytes, settings.max_image_pixels)
        check_camera_fits_image(camera, width, height)
    except ApiError as exc:
        message = exc.message.removeprefix("image: ").removeprefix("image ")
        raise ApiError(exc.status, exc.code, f"{name}: {message}") from None
    suffix = ".png" if data[:8] == b"\x89PNG\r\n\x1a\n" else ".jpg"
    path = staging / "images" / f"{k:05d}{suffix}"
    await run_in_threadpool(path.write_bytes, data)
    return path


def _read_camera_poses(
    service: Service, row: MapRow, path: Path, n_images: int, in_map_frame: bool = True
) -> np.ndarray:
    """(N, 4, 4) poses, one per image; T_map_camera ones each within the map's reach of a panorama (422
    otherwise). Odometry (``in_map_frame`` False) may lie in any frame."""
    try:
        poses = np.asarray(read_trajectory(path).poses, np.float64)
    except TrajectoryError as exc:
        raise TrajectoryError(str(exc).replace(str(path), "poses")) from None
    if len(poses) != n_images:
        raise ApiError(
            422,
            "invalid_trajectory",
            f"poses: {len(poses)} poses for {n_images} images (one per image, in order)",
        )
    if in_map_frame:
        _check_within_reach(service, row, poses[:, :3, 3], "poses", "pose", "T_map_camera")
    return poses


def _read_prior_positions(service: Service, row: MapRow, path: Path, n_images: int) -> np.ndarray:
    """(N, 3) prior positions in the map frame, one "x y z" row per image ('#' comments), 422 otherwise."""
    rows = []
    for number, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), start=1):
        text = line.split("#", 1)[0].strip()
        if not text:
            continue
        try:
            values = [float(v) for v in text.replace(",", " ").split()]
        except ValueError:
            values = []
        if len(values) != 3 or not np.all(np.isfinite(values)):
            raise ApiError(
                422, "invalid_trajectory", f"priors: line {number} is not three finite numbers x y z"
            )
        rows.append(values)
    if len(rows) != n_images:
        raise ApiError(
            422,
            "invalid_trajectory",
            f"priors: {len(rows)} positions for {n_images} images (one per image, in order)",
        )
    positions = np.asarray(rows, np.float64)
    _check_within_reach(service, row, positions, "priors", "position", "positions")
    return positions


def _check_within_reach(
    service: Service, row: MapRow, positions: np.ndarray, part: str, item: str, what: str
) -> None:
    """422 naming the first of ``positions`` (N, 3) beyond the map's reach of every panorama."""
    panoramas = service.repository.panoramas(row.id)
    centres = np.array([[p.x, p.y, p.z] for p in panoramas], np.float64)
    reach = map_config_from_params(row.params, row.backend).projection.radius_m
    distance = np.linalg.norm(positions[:, None, :] - centres[None], axis=2).min(axis=1)
    far = np.flatnonzero(distance > reach)
    if len(far):
        k = int(far[0])
        raise ApiError(
            422,
            "invalid_trajectory",
            f"{part}: {item} {k} lies {distance[k]:.1f} m from the nearest panorama, "
            f"beyond the map's {reach:g} m "
            f"reach ({len(far)} of {len(positions)} {part} are): {part} must be {what} in this map's frame",
        )


# --- panoramas and jobs ------------------------------------------------------------------------------------
@dataclass
class PanoramaLayout:
    """A ready map's panoramas in the map frame and on its horizontal plane."""

    up: np.ndarray  # (3,) the map's up direction
    basis: np.ndarray  # (2, 3) the horizontal plane's axes (top view = basis @ position)
    indices: list[int]
    positions: np.ndarray  # (N, 3)
    top_views: list[np.ndarray]  # (2,) each


def panorama_layout(service: Service, map_id: str) -> PanoramaLayout:
    ready_map(service, map_id)
    rows = service.repository.panoramas(map_id)
    positions = np.array([[r.x, r.y, r.z] for r in rows], np.float64).reshape(-1, 3)
    rotations = Rotation.from_quat([[r.qx, r.qy, r.qz, r.qw] for r in rows]) if rows else None
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    if rotations is not None:
        poses[:, :3, :3] = rotations.as_matrix()
    poses[:, :3, 3] = positions
    up = map_up_direction(poses) if rows else np.array([0.0, 0.0, 1.0])
    basis = np.stack(horizontal_basis(up))
    return PanoramaLayout(up, basis, [r.index for r in rows], positions, [basis @ p for p in positions])


def panorama_file(service: Service, map_id: str, index: int) -> Path:
    """The PNG of a ready map's panorama ``index`` (404 no such panorama, 503 missing file)."""
    map_row = ready_map(service, map_id)
    n_panoramas = map_row.n_panoramas or 0
    # Checked before the query: SQLite cannot bind an index beyond int64 (OverflowError).
    row = service.repository.panorama(map_id, index) if 0 <= index < n_panoramas else None
    if row is None:
        raise ApiError(
            404, "panorama_not_found", f"map {map_id}: no panorama {index} (it has 0..{n_panoramas - 1})"
        )
    path = service.worker.map_dir(map_id) / row.image_path
    if not path.is_file() and not service.map_store.shared:  # another host ingested it: in the store
        try:
            service.map_store.get_file(map_id, row.image_path, path)
        except MapDatabaseError as exc:
            raise ApiError(503, "map_unavailable", str(exc)) from None
    if not path.is_file():
        raise ApiError(503, "map_unavailable", f"map {map_id}: file missing: {row.image_path}")
    return path


def get_job(service: Service, job_id: str) -> JobRow:
    row = service.repository.get_job(job_id)
    if row is None:
        raise ApiError(404, "job_not_found", f"job {job_id}: no such job")
    return row


# --- relocalization ----------------------------------------------------------------------------------------
@dataclass
class Query:
    camera: CameraIn
    prior: PriorIn | None
    options: RelocalizeOptions
    data: bytes  # the image file as uploaded (PNG or JPEG)
    stream: StreamIn | None = None


@dataclass
class Relocalization:
    result: RelocalizationResult
    timings: dict[str, float]  # ms per stage
    thresholds: Thresholds  # the gate of the relocalizer that answered
    matches: list[ViewMatchesOut] | None  # with options.return_matches
    stream: StreamOut | None = None  # with a stream part


def check_query(service: Service, row: MapRow, query: Query) -> None:
    """Check the image header and the camera's working size (422/413; 503 for stale stored settings)."""
    settings, camera = service.settings, query.camera
    width, height = check_image_header(query.data, settings.max_image_bytes, settings.max_image_pixels)
    check_camera_fits_image(camera, width, height)
    try:
        projection = map_config_from_params(row.params, row.backend).projection  # what the map was built with
    except MapParamsError as exc:
        raise _invalid_stored_settings(row.id, exc) from None
    check_working_size(camera, projection.face_px, projection.hec, settings.max_image_pixels)
    if query.stream is not None and len(query.stream.earlier) + 1 > settings.max_stream_frames:
        raise ApiError(
            422,
            "invalid_request",
            f"stream.earlier names {len(query.stream.earlier)} frames; a query joins at most "
            f"{settings.max_stream_frames} frames (max_stream_frames), this one included",
        )


async def relocalize(
    service: Service, map_id: str, query: Query, received: float, model_sha256: str | None = None
) -> Relocalization:
    """One relocalization through the gate (503 overloaded) on the relocalization threads.

    ``received``: the request's perf_counter, for the validation, queue and request_total timings."""
    validated = time.perf_counter()
    try:
        async with service.gate.slot():
            started = time.perf_counter()
            answer = await asyncio.get_running_loop().run_in_executor(
                service.executor, _relocalize_blocking, service, map_id, query, model_sha256
            )
    except ApiError as exc:
        if exc.code == "overloaded":
            service.metrics.rejected.inc()
        raise
    answer.timings["validation"] = (validated - received) * 1000.0
    answer.timings["queue"] = (started - validated) * 1000.0
    answer.timings["request_total"] = (time.perf_counter() - received) * 1000.0
    return answer


def _relocalize_blocking(
    service: Service, map_id: str, query: Query, model_sha256: str | None
) -> Relocalization:
    prior, options = query.prior, query.options
    timings: dict[str, float] = {}
    started = time.perf_counter()
    image = decode_image(query.data)
    timings["decode"] = (time.perf_counter() - started) * 1000.0
    started = time.perf_counter()
    try:
        loaded = service.registry.get(map_id, model_sha256)
    except MapDatabaseError as exc:  # its message names the map and its files relative to the map's directory
        if service.repository.get_map(map_id) is None:
            raise _map_not_found(map_id) from None
        raise ApiError(503, "map_unavailable", str(exc)) from None
    except MapParamsError as exc:
        raise _invalid_stored_settings(map_id, exc) from None
    load_ms = (time.perf_counter() - started) * 1000.0
    if load_ms > 1.0:
        timings["map_load"] = load_ms
    relocalizer = loaded.relocalizer
    held: dict[str, StreamedFrame] = {}
    if query.stream is not None:  # the earlier frames this replica still holds, before this one is matched
        key = (map_id, model_sha256, query.stream.id)
        held = service.streams.get(key, [e.frame for e in query.stream.earlier])
    rankings = [
        EarlierRanking(held[e.frame].ranked, np.asarray(e.T_ref_camera, np.float64))
        for e in (query.stream.earlier if query.stream is not None else [])
        if e.frame in held and held[e.frame].ranked
    ]
    result, retrieval, trace = relocalizer.relocalize_detailed(
        image,
        query.camera.to_camera(),
        None if prior is None else prior.to_prior(),
        top_k=options.top_k,
        top_k_prime=options.top_k_prime,
        earlier=rankings,
    )
    stream = None
    if query.stream is not None:
        own = retrieval.own_ranking if result.mode != "tracking" else []
        traces = compact_traces(trace.rounds[0]) if trace.rounds else []
        service.streams.put(key, query.stream.frame, query.camera.to_camera(), traces, own)
        result, stream = _join_stream(held, relocalizer, query, image, result, traces, own_pose(result))
    matches = None
    if options.return_matches and trace.rounds:
        views, pnp = trace.rounds[-1], trace.pnp[-1] if trace.pnp else None
        width = N_FACES * loaded.database.face_px
        matches = [ViewMatchesOut.from_trace(view, view_inliers(views, view, pnp), width) for view in views]
    # The gate of the relocalizer that answered: the map's settings as loaded (a PATCH reloads the map).
    thresholds = Thresholds.of(relocalizer.config, relocalizer.gate)
    return Relocalization(result, timings, thresholds, matches, stream)


def _join_stream(
    held: dict[str, StreamedFrame],
    relocalizer: Relocalizer,
    query: Query,
    image: np.ndarray,
    result: RelocalizationResult,
    traces: list[ViewTrace],
    pose: np.ndarray | None,
) -> tuple[RelocalizationResult, StreamOut]:
    """With the earlier frames the service held (``held``), the pose of all of them solved as one
    generalized camera (this frame's camera: its ``traces``, its own PnP ``pose``); else ``result``."""
    stream = query.stream
    assert stream is not None  # the caller checks
    camera = query.camera.to_camera()
    used = [e for e in stream.earlier if e.frame in held]
    out = StreamOut(
        id=stream.id,
        frame=stream.frame,
        used_frames=[stream.frame] + [e.frame for e in used],
        missing_frames=[e.frame for e in stream.earlier if e.frame not in held],
    )
    if not used:
        return result, out
    this = QueryFrame(image, camera, np.eye(4), traces, own_pose=pose)
    kept = [
        (held[e.frame].camera, np.asarray(e.T_ref_camera, np.float64), held[e.frame].traces) for e in used
    ]
    prior = None if query.prior is None else query.prior.to_prior()
    joint = join_kept_frames(relocalizer, this, kept, prior, result.mode)
    timings = {**result.timings_ms, **{f"frames_{k}": v for k, v in joint.timings_ms.items()}}
    timings["total"] = result.timings_ms.get("total", 0.0) + joint.timings_ms.get("total", 0.0)
    return replace(joint, timings_ms=timings), out


def _invalid_stored_settings(map_id: str, exc: MapParamsError) -> ApiError:
    """503 for a map whose stored settings predate a check they fail."""
    return ApiError(
        503,
        "map_unavailable",
        f"map {map_id}: its stored settings are invalid ({exc}); an operator can replace them with "
        f"PATCH /v1/maps/{map_id}",
    )
