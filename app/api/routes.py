"""HTTP routes: maps and ingest jobs (operator writes), relocalization (robot), health, readiness, metrics."""

from __future__ import annotations

import asyncio
import time
from pathlib import Path
from typing import Annotated

import numpy as np
from fastapi import APIRouter, Depends, File, Form, Request, Response, UploadFile
from fastapi.responses import FileResponse
from fastapi.security import HTTPBearer
from prometheus_client import CONTENT_TYPE_LATEST
from scipy.spatial.transform import Rotation
from starlette.concurrency import run_in_threadpool

from app.api.errors import ApiError
from app.api.models import (
    AdaptationCreated,
    AdaptationParamsIn,
    CameraIn,
    ErrorBody,
    Health,
    JobInfo,
    MapCreated,
    MapInfo,
    MapList,
    MapSettingsIn,
    PanoramaList,
    PanoramaOut,
    PriorIn,
    Readiness,
    RelocalizeOptions,
    RelocalizeResponse,
    Thresholds,
    ViewMatchesOut,
    json_part_description,
)
from app.api.service import Service
from app.api.uploads import (
    CLOUD_SUFFIXES,
    TRAJECTORY_SUFFIXES,
    check_camera_fits_image,
    check_image_header,
    check_working_size,
    copy_limited,
    decode_image,
    parse_json_part,
    parse_params,
    remove_tree,
    upload_suffix,
)
from app.errors import MapDatabaseError, TrajectoryError
from app.geometry import horizontal_basis, map_up_direction
from app.localization.pipeline import view_inliers
from app.projection.hec import N_FACES
from app.storage.db import MapStatus
from app.storage.jobs import (
    ADAPTATION_DIR,
    AdaptationRequest,
    IngestRequest,
    MapParamsError,
    localization_config_from_params,
    map_config_from_params,
)
from app.storage.repository import MapBusy, NotFound, new_id

# Declares the bearer scheme in the OpenAPI document; the AuthMiddleware does the checking (before the body).
bearer = HTTPBearer(auto_error=False, description="API key: Authorization: Bearer <key>")

_ERRORS = {status: {"model": ErrorBody} for status in (401, 403, 404, 409, 413, 422, 501, 503)}

router = APIRouter(
    prefix="/v1", dependencies=[Depends(bearer)], responses={401: _ERRORS[401], 403: _ERRORS[403]}
)
probes = APIRouter()


def service_of(request: Request) -> Service:
    return request.app.state.service


def _map_or_404(service: Service, map_id: str):
    row = service.repository.get_map(map_id)
    if row is None:
        raise ApiError(404, "map_not_found", f"map {map_id}: no such map")
    return row


def _ready_map(service: Service, map_id: str):
    row = _map_or_404(service, map_id)
    if row.status == MapStatus.damaged.value:  # a file changed on disk since it was ready (Service.recheck_maps)
        raise ApiError(503, "map_unavailable", row.message or f"map {map_id}: damaged on disk")
    if row.status != MapStatus.ready.value:
        detail = f" ({row.message})" if row.message else ""
        raise ApiError(409, "map_not_ready", f"map {map_id}: status is {row.status}{detail}")
    return row


def _invalid_stored_settings(map_id: str, exc: MapParamsError) -> ApiError:
    """A map whose stored settings no longer pass the checks (stored before a check existed)."""
    return ApiError(
        503,
        "map_unavailable",
        f"map {map_id}: its stored settings are invalid ({exc}); an operator can replace them with "
        f"PATCH /v1/maps/{map_id}",
    )


def _map_info(service: Service, row) -> MapInfo:
    job = service.repository.latest_job_for_map(row.id)
    return MapInfo.from_row(row, None if job is None else job.id)


# --- maps ------------------------------------------------------------------------------------------------
@router.post(
    "/maps",
    status_code=202,
    response_model=MapCreated,
    responses={413: _ERRORS[413], 422: _ERRORS[422]},
    summary="Upload a cloud + trajectory; the map database is built by a background job (operator).",
)
async def create_map(
    request: Request,
    response: Response,
    cloud: Annotated[
        UploadFile, File(description="Point cloud with intensity: PCD, PLY, LAS, LAZ, KITTI .bin, NPY, NPZ.")
    ],
    trajectory: Annotated[
        UploadFile, File(description="Trajectory of the map sensor: TUM (8 columns) or KITTI (12).")
    ],
    name: Annotated[str, Form(min_length=1, max_length=200)],
    params: Annotated[
        str | None,
        Form(
            description='JSON: {"interval_m", "radius_m", "face_px", "backend", "max_keypoints_per_face", '
            '"projection": {...}, "retrieval": {...}}'
        ),
    ] = None,
) -> MapCreated:
    service = service_of(request)
    settings = service.settings
    params_dict = parse_params(params)
    try:
        config = map_config_from_params(params_dict, settings.backend)
    except MapParamsError as exc:
        raise ApiError(422, "invalid_params", str(exc)) from None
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
        await run_in_threadpool(_check_trajectory, trajectory_path, cloud_path)
        _, job = await run_in_threadpool(
            service.repository.create_map_with_job, name, config.backend, params_dict, map_id
        )
    except BaseException:
        remove_tree(upload_dir.parent)
        raise
    service.worker.submit(
        IngestRequest(job.id, map_id, cloud_path, trajectory_path, params_dict, settings.backend)
    )
    response.headers["Location"] = f"/v1/jobs/{job.id}"
    return MapCreated(map_id=map_id, job_id=job.id)


def _check_trajectory(path: Path, cloud_path: Path) -> None:
    """Read the trajectory and check it against the cloud's extent now, so that a bad one, or one in another
    frame or unit than the cloud, is a 422 instead of a failed job (point_cloud_extent: LAS headers and
    memory-mapped .bin/.npy are cheap; the other formats are read once more by the job)."""
    from app.errors import PointCloudError
    from app.io.pointcloud import point_cloud_extent
    from app.io.trajectory import check_trajectory_fits_extent, read_trajectory

    try:
        trajectory = read_trajectory(path)
        low, high = point_cloud_extent(cloud_path)
        check_trajectory_fits_extent(trajectory, low, high, cloud_source="cloud")
    except TrajectoryError as exc:
        raise TrajectoryError(str(exc).replace(str(path), "trajectory")) from None
    except PointCloudError as exc:
        raise PointCloudError(str(exc).replace(str(cloud_path), "cloud")) from None


@router.get("/maps", response_model=MapList, summary="All maps with their status.")
def list_maps(request: Request) -> MapList:
    service = service_of(request)
    rows = service.repository.list_maps()
    return MapList(maps=[_map_info(service, row) for row in rows])


@router.get("/maps/{map_id}", response_model=MapInfo, responses={404: _ERRORS[404]})
def get_map(request: Request, map_id: str) -> MapInfo:
    service = service_of(request)
    return _map_info(service, _map_or_404(service, map_id))


@router.patch(
    "/maps/{map_id}",
    response_model=MapInfo,
    responses={404: _ERRORS[404], 409: _ERRORS[409], 422: _ERRORS[422]},
    summary="Change a map's fine-stage settings (operator); the next relocalization uses them.",
)
def update_map(request: Request, map_id: str, settings: MapSettingsIn) -> MapInfo:
    service = service_of(request)
    row = _map_or_404(service, map_id)
    if row.status == MapStatus.ingesting.value:
        raise ApiError(409, "map_not_ready", f"map {map_id}: status is {row.status}")
    params = {**row.params, "localization": settings.localization}
    try:
        localization_config_from_params(params)
    except MapParamsError as exc:
        raise ApiError(422, "invalid_params", str(exc)) from None
    with service.registry.exclusive(map_id):  # reloaded with the new settings on its next request
        row = service.repository.set_map_params(map_id, params)
    return _map_info(service, row)


@router.delete(
    "/maps/{map_id}",
    status_code=204,
    responses={404: _ERRORS[404], 409: _ERRORS[409]},
    summary="Delete a map (operator); refused while its ingest runs.",
)
def delete_map(request: Request, map_id: str) -> Response:
    service = service_of(request)
    row = _map_or_404(service, map_id)
    if row.status == MapStatus.ingesting.value:
        raise ApiError(
            409, "map_busy", f"map {map_id}: its ingest job is still running; delete it afterwards"
        )
    _refuse_if_busy(service, map_id)
    service.registry.evict(map_id)
    try:
        service.repository.delete_map(map_id)
    except NotFound:
        raise ApiError(404, "map_not_found", f"map {map_id}: no such map") from None
    # Rows first, files second: a crash in between leaves an unclaimed directory, removed at start-up.
    remove_tree(service.worker.map_dir(map_id))
    return Response(status_code=204)


@router.post(
    "/maps/{map_id}/adaptation",
    status_code=202,
    response_model=AdaptationCreated,
    responses={s: _ERRORS[s] for s in (404, 409, 413, 422, 501)},
    summary="Adapt a ready map's feature model to the mapping run's camera images (operator).",
    description="Fine-tunes XFeat's descriptors on the uploaded camera images against the map rendered at "
    "their poses, then re-extracts the map's features with the new model, in a background job (kind adapt). "
    "The map keeps answering relocalizations on its current model until the job succeeds. Poses are the "
    "cameras' T_map_camera (camera x right, y down, z forward) in this map's frame, one per image in upload "
    "order, as TUM (8 columns) or KITTI (12). Never upload the images you will evaluate on.",
)
async def adapt_map(
    request: Request,
    response: Response,
    map_id: str,
    images: Annotated[list[UploadFile], File(description="The mapping run's camera images, PNG or JPEG.")],
    poses: Annotated[UploadFile, File(description="One T_map_camera per image, in upload order (TUM or KITTI).")],
    camera: Annotated[
        str, Form(description='JSON intrinsics of every image: {"width", "height", "fx", "fy", "cx", "cy"}')
    ],
    params: Annotated[
        str | None,
        Form(description='JSON: {"iterations", "learning_rate", "keep_weight", "max_shift", "scales", "seed"}'),
    ] = None,
) -> AdaptationCreated:
    service = service_of(request)
    settings = service.settings
    row = await run_in_threadpool(_ready_map, service, map_id)
    unavailable = service.worker.adaptation_unavailable()
    if unavailable is not None:
        raise ApiError(501, "adaptation_unavailable", unavailable)
    if row.backend != "xfeat":
        raise ApiError(
            422,
            "invalid_request",
            f"map {map_id} uses the {row.backend} backend; adaptation fine-tunes XFeat (maps built with xfeat)",
        )
    await run_in_threadpool(_refuse_if_busy, service, map_id)
    camera_in = parse_json_part("camera", camera, CameraIn)
    if camera_in is None:
        raise ApiError(422, "invalid_camera", "camera: required")
    config = (parse_json_part("params", params, AdaptationParamsIn) or AdaptationParamsIn()).to_config()
    if len(images) > settings.max_adaptation_images:
        raise ApiError(
            413, "payload_too_large", f"images: {len(images)} exceeds the limit of {settings.max_adaptation_images}"
        )
    staging = service.worker.map_dir(map_id) / ADAPTATION_DIR / f".upload-{new_id()}"
    try:
        (staging / "images").mkdir(parents=True)
        image_paths = [await _save_adaptation_image(settings, camera_in, k, part, staging) for k, part in
                       enumerate(images)]
        poses_path = staging / "poses.txt"
        await run_in_threadpool(copy_limited, poses.file, poses_path, settings.max_trajectory_bytes, "poses")
        pose_array = await run_in_threadpool(_read_camera_poses, service, row, poses_path, len(image_paths))
        try:
            job = await run_in_threadpool(service.repository.create_adaptation_job, map_id)
        except MapBusy as exc:
            raise ApiError(409, "map_busy", str(exc)) from None
        except NotFound:  # deleted while its images were uploading
            raise ApiError(404, "map_not_found", f"map {map_id}: no such map") from None
        work_dir = service.worker.adaptation_dir(map_id, job.id)
        staging.rename(work_dir)
    except BaseException:
        remove_tree(staging)
        raise
    service.worker.submit(
        AdaptationRequest(
            job.id,
            map_id,
            work_dir,
            tuple(work_dir / "images" / p.name for p in image_paths),
            pose_array,
            camera_in.to_camera(),
            config,
        )
    )
    response.headers["Location"] = f"/v1/jobs/{job.id}"
    return AdaptationCreated(map_id=map_id, job_id=job.id)


def _refuse_if_busy(service: Service, map_id: str) -> None:
    running = service.repository.unfinished_job_for_map(map_id)
    if running is not None:
        raise ApiError(
            409, "map_busy", f"map {map_id}: its {running.kind} job {running.id} is still {running.state}"
        )


async def _save_adaptation_image(settings, camera: CameraIn, k: int, part: UploadFile, staging: Path) -> Path:
    """Header and intrinsics checks of one uploaded image (422/413 naming it), then written to staging."""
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


def _read_camera_poses(service: Service, row, path: Path, n_images: int):
    """(N, 4, 4) T_map_camera, one per image, each within the map's reach of a panorama (422 otherwise)."""
    import numpy as np

    from app.io.trajectory import read_trajectory

    try:
        poses = np.asarray(read_trajectory(path).poses, np.float64)
    except TrajectoryError as exc:
        raise TrajectoryError(str(exc).replace(str(path), "poses")) from None
    if len(poses) != n_images:
        raise ApiError(
            422, "invalid_trajectory", f"poses: {len(poses)} poses for {n_images} images (one per image, in order)"
        )
    panoramas = service.repository.panoramas(row.id)
    centres = np.array([[p.x, p.y, p.z] for p in panoramas], np.float64)
    reach = map_config_from_params(row.params, row.backend).projection.radius_m
    distance = np.linalg.norm(poses[:, None, :3, 3] - centres[None], axis=2).min(axis=1)
    far = np.flatnonzero(distance > reach)
    if len(far):
        k = int(far[0])
        raise ApiError(
            422,
            "invalid_trajectory",
            f"poses: pose {k} lies {distance[k]:.1f} m from the nearest panorama, beyond the map's {reach:g} m "
            f"reach ({len(far)} of {len(poses)} poses are): poses must be T_map_camera in this map's frame",
        )
    return poses


@router.get(
    "/maps/{map_id}/panoramas",
    response_model=PanoramaList,
    responses={404: _ERRORS[404], 409: _ERRORS[409]},
    summary="The map's panoramas: positions in the map frame and on its horizontal plane (robot).",
)
def list_panoramas(request: Request, map_id: str) -> PanoramaList:
    service = service_of(request)
    _ready_map(service, map_id)
    rows = service.repository.panoramas(map_id)
    positions = np.array([[r.x, r.y, r.z] for r in rows], np.float64).reshape(-1, 3)
    rotations = Rotation.from_quat([[r.qx, r.qy, r.qz, r.qw] for r in rows]) if rows else None
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    if rotations is not None:
        poses[:, :3, :3] = rotations.as_matrix()
    poses[:, :3, 3] = positions
    up = map_up_direction(poses) if rows else np.array([0.0, 0.0, 1.0])
    basis = np.stack(horizontal_basis(up))
    return PanoramaList(
        map_id=map_id, up=up.tolist(), top_view_basis=basis.tolist(),
        panoramas=[PanoramaOut(index=r.index, position=p.tolist(), top_view=(basis @ p).tolist())
                   for r, p in zip(rows, positions, strict=True)],
    )


@router.get(
    "/maps/{map_id}/panoramas/{index}.png",
    response_class=FileResponse,
    responses={200: {"content": {"image/png": {}}}, 404: _ERRORS[404], 409: _ERRORS[409], 503: _ERRORS[503]},
    summary="One panorama of the map as a PNG (HEC faces front, right, back, left).",
)
def panorama_png(request: Request, map_id: str, index: int) -> FileResponse:
    service = service_of(request)
    map_row = _ready_map(service, map_id)
    n_panoramas = map_row.n_panoramas or 0
    # Checked before the query: SQLite cannot bind an index beyond int64 (OverflowError).
    row = service.repository.panorama(map_id, index) if 0 <= index < n_panoramas else None
    if row is None:
        raise ApiError(
            404, "panorama_not_found", f"map {map_id}: no panorama {index} (it has 0..{n_panoramas - 1})"
        )
    path = service.worker.map_dir(map_id) / row.image_path
    if not path.is_file():
        raise ApiError(503, "map_unavailable", f"map {map_id}: file missing: {row.image_path}")
    return FileResponse(path, media_type="image/png")


@router.get("/jobs/{job_id}", response_model=JobInfo, responses={404: _ERRORS[404]})
def get_job(request: Request, job_id: str) -> JobInfo:
    row = service_of(request).repository.get_job(job_id)
    if row is None:
        raise ApiError(404, "job_not_found", f"job {job_id}: no such job")
    return JobInfo.from_row(row)


# --- relocalization --------------------------------------------------------------------------------------
@router.post(
    "/maps/{map_id}/relocalize",
    response_model=RelocalizeResponse,
    responses={s: _ERRORS[s] for s in (404, 409, 413, 422, 503)},
    summary="Camera pose of one query image in the map (robot).",
)
async def relocalize(
    request: Request,
    map_id: str,
    image: Annotated[UploadFile, File(description="Query image, PNG or JPEG (gray or colour).")],
    camera: Annotated[
        str, Form(description='JSON: {"width", "height", "fx", "fy", "cx", "cy", "distortion": []}')
    ],
    prior: Annotated[
        str | None,
        Form(
            description=json_part_description(
                PriorIn, '{"position": [x, y, z], "radius_m", "heading_deg", "heading_tolerance_deg"}'
            )
        ),
    ] = None,
    options: Annotated[str | None, Form(description='JSON: {"top_k", "top_k_prime"}')] = None,
) -> RelocalizeResponse:
    received = time.perf_counter()
    service = service_of(request)
    settings = service.settings
    row = await run_in_threadpool(_ready_map, service, map_id)  # a database query: off the event loop
    camera_in = parse_json_part("camera", camera, CameraIn)
    if camera_in is None:
        raise ApiError(422, "invalid_camera", "camera: required")
    prior_in = parse_json_part("prior", prior, PriorIn)
    options_in = parse_json_part("options", options, RelocalizeOptions) or RelocalizeOptions()
    data = await image.read(settings.max_image_bytes + 1)
    width, height = check_image_header(data, settings.max_image_bytes, settings.max_image_pixels)
    check_camera_fits_image(camera_in, width, height)
    try:
        projection = map_config_from_params(row.params, row.backend).projection  # what the map was built with
    except MapParamsError as exc:
        raise _invalid_stored_settings(map_id, exc) from None
    check_working_size(camera_in, projection.face_px, projection.hec, settings.max_image_pixels)
    validated = time.perf_counter()
    try:
        async with service.gate.slot():
            started = time.perf_counter()
            result, timings, thresholds, matches = await asyncio.get_running_loop().run_in_executor(
                service.executor, _relocalize_blocking, service, map_id, data, camera_in, prior_in, options_in
            )
    except ApiError as exc:
        if exc.code == "overloaded":
            service.metrics.rejected.inc()
        raise
    timings["validation"] = (validated - received) * 1000.0
    timings["queue"] = (started - validated) * 1000.0
    timings["request_total"] = (time.perf_counter() - received) * 1000.0
    response = RelocalizeResponse.from_result(map_id, result, timings, thresholds)
    response.matches = matches
    service.metrics.observe_relocalization(response.status, response.reason, response.timings_ms, response.mode)
    return response


def _relocalize_blocking(
    service: Service,
    map_id: str,
    data: bytes,
    camera: CameraIn,
    prior: PriorIn | None,
    options: RelocalizeOptions,
):
    timings: dict[str, float] = {}
    started = time.perf_counter()
    image = decode_image(data)
    timings["decode"] = (time.perf_counter() - started) * 1000.0
    started = time.perf_counter()
    try:
        loaded = service.registry.get(map_id)
    except MapDatabaseError as exc:  # its message names the map and its files relative to the map's directory
        if service.repository.get_map(map_id) is None:
            raise ApiError(404, "map_not_found", f"map {map_id}: no such map") from None
        raise ApiError(503, "map_unavailable", str(exc)) from None
    except MapParamsError as exc:
        raise _invalid_stored_settings(map_id, exc) from None
    load_ms = (time.perf_counter() - started) * 1000.0
    if load_ms > 1.0:
        timings["map_load"] = load_ms
    relocalizer = loaded.relocalizer
    result, _retrieval, trace = relocalizer.relocalize_detailed(
        image,
        camera.to_camera(),
        None if prior is None else prior.to_prior(),
        top_k=options.top_k,
        top_k_prime=options.top_k_prime,
    )
    matches = None
    if options.return_matches and trace.rounds:
        views, pnp = trace.rounds[-1], trace.pnp[-1] if trace.pnp else None
        width = N_FACES * loaded.database.face_px
        matches = [ViewMatchesOut.from_trace(view, view_inliers(views, view, pnp), width) for view in views]
    # The gate of the relocalizer that answered: the map's settings as loaded (a PATCH reloads the map).
    return result, timings, Thresholds.of(relocalizer.config, relocalizer.gate), matches


# --- probes ----------------------------------------------------------------------------------------------
@probes.get("/healthz", response_model=Health, summary="The process answers.")
async def healthz() -> Health:
    return Health()


@probes.get(
    "/readyz",
    response_model=Readiness,
    responses={503: {"model": Readiness}},
    summary="Database reachable and at the newest schema, feature backend loaded.",
)
async def readyz(request: Request, response: Response) -> Readiness:
    checks = await run_in_threadpool(service_of(request).readiness)
    ready = all(value == "ok" for value in checks.values())
    response.status_code = 200 if ready else 503
    return Readiness(ready=ready, checks=checks)


@probes.get(
    "/metrics",
    response_class=Response,
    responses={200: {"content": {CONTENT_TYPE_LATEST: {}}}},
    summary="Prometheus text format.",
)
async def metrics(request: Request) -> Response:
    body = await run_in_threadpool(service_of(request).metrics.render)
    return Response(body, media_type=CONTENT_TYPE_LATEST)
