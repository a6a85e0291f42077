"""HTTP routes; each parses its request, calls one function of app.api.operations and builds the response."""

from __future__ import annotations

import time
from typing import Annotated

from fastapi import APIRouter, Depends, File, Form, Response, UploadFile
from fastapi.responses import FileResponse
from prometheus_client import CONTENT_TYPE_LATEST
from starlette.concurrency import run_in_threadpool

from app.api import operations
from app.api.deps import ServiceDep, bearer
from app.api.models import (
    AdaptationCreated,
    AdaptationParamsIn,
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
    StreamIn,
    json_part_description,
)
from app.api.uploads import parse_camera, parse_json_part, parse_params
from app.config import PRESETS

_ERRORS = {status: {"model": ErrorBody} for status in (401, 403, 404, 409, 413, 422, 501, 503)}

router = APIRouter(
    prefix="/v1", dependencies=[Depends(bearer)], responses={401: _ERRORS[401], 403: _ERRORS[403]}
)
probes = APIRouter()


# --- maps ------------------------------------------------------------------------------------------------
MAP_PARAMS_DESCRIPTION = (
    f'JSON: {{"preset" (one of {", ".join(PRESETS)}), "interval_m", "radius_m", "face_px", "backend", '
    '"max_keypoints_per_face", "descriptor_precision" (float32, float16), "store_panoramas" (false: '
    'panoramas rendered from the points on request, ~0.9 MB less per panorama on disk), "projection": {...}, '
    '"retrieval": {...}, "localization": {...}}; stored with the map'
)


@router.post(
    "/maps",
    status_code=202,
    response_model=MapCreated,
    responses={413: _ERRORS[413], 422: _ERRORS[422]},
    summary="Upload a cloud + trajectory; the map database is built by a background job (operator).",
)
async def create_map(
    service: ServiceDep,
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
            description=MAP_PARAMS_DESCRIPTION,
        ),
    ] = None,
) -> MapCreated:
    map_id, job_id = await operations.create_map(service, name, parse_params(params), cloud, trajectory)
    response.headers["Location"] = f"/v1/jobs/{job_id}"
    return MapCreated(map_id=map_id, job_id=job_id)


@router.get("/maps", response_model=MapList, summary="All maps with their status.")
def list_maps(service: ServiceDep) -> MapList:
    return MapList(maps=[MapInfo.from_row(row, job_id) for row, job_id in operations.list_maps(service)])


@router.get("/maps/{map_id}", response_model=MapInfo, responses={404: _ERRORS[404]})
def get_map(service: ServiceDep, map_id: str) -> MapInfo:
    row = operations.map_or_404(service, map_id)
    return MapInfo.from_row(row, operations.latest_job_id(service, map_id))


@router.patch(
    "/maps/{map_id}",
    response_model=MapInfo,
    responses={404: _ERRORS[404], 409: _ERRORS[409], 422: _ERRORS[422]},
    summary="Change a map's fine-stage settings (operator); the next relocalization uses them.",
)
def update_map(service: ServiceDep, map_id: str, settings: MapSettingsIn) -> MapInfo:
    row = operations.update_map_settings(service, map_id, settings.localization)
    return MapInfo.from_row(row, operations.latest_job_id(service, map_id))


@router.delete(
    "/maps/{map_id}",
    status_code=204,
    responses={404: _ERRORS[404], 409: _ERRORS[409]},
    summary="Delete a map (operator); refused while its ingest runs.",
)
def delete_map(service: ServiceDep, map_id: str) -> Response:
    operations.delete_map(service, map_id)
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
    "order, as TUM (8 columns) or KITTI (12). A map without camera poses (LiDAR only): upload a drive's "
    'images in order with its odometry as the poses and params {"poses": "odometry"}, and optionally '
    "priors (e.g. GNSS): the job localizes the drive first and trains on its own confident answers. "
    "Never upload the images you will evaluate on.",
)
async def adapt_map(
    service: ServiceDep,
    response: Response,
    map_id: str,
    images: Annotated[list[UploadFile], File(description="The mapping run's camera images, PNG or JPEG.")],
    poses: Annotated[
        UploadFile, File(description="One T_map_camera per image, in upload order (TUM or KITTI).")
    ],
    camera: Annotated[
        str, Form(description='JSON intrinsics of every image: {"width", "height", "fx", "fy", "cx", "cy"}')
    ],
    params: Annotated[
        str | None,
        Form(
            description='JSON: {"iterations", "learning_rate", "keep_weight", "max_shift", "scales", "seed", '
            '"poses", "label_frames", "label_min_inliers", "label_prior_radius_m", "min_labels", '
            '"label_odometry_reach_m"}'
        ),
    ] = None,
    priors: Annotated[
        UploadFile | None,
        File(
            description='With poses "odometry": one "x y z" row per image, in upload order, each the '
            "centre of that image's prior in the map frame (radius label_prior_radius_m); without: global "
            "queries."
        ),
    ] = None,
) -> AdaptationCreated:
    row = await run_in_threadpool(operations.adaptable_map, service, map_id)
    camera_in = parse_camera(camera)
    config = (parse_json_part("params", params, AdaptationParamsIn) or AdaptationParamsIn()).to_config()
    job_id = await operations.adapt_map(
        service, row, images, poses.file, camera_in, config, None if priors is None else priors.file
    )
    response.headers["Location"] = f"/v1/jobs/{job_id}"
    return AdaptationCreated(map_id=map_id, job_id=job_id)


@router.get(
    "/maps/{map_id}/panoramas",
    response_model=PanoramaList,
    responses={404: _ERRORS[404], 409: _ERRORS[409]},
    summary="The map's panoramas: positions in the map frame and on its horizontal plane (robot).",
)
def list_panoramas(service: ServiceDep, map_id: str) -> PanoramaList:
    layout = operations.panorama_layout(service, map_id)
    return PanoramaList(
        map_id=map_id,
        up=layout.up.tolist(),
        top_view_basis=layout.basis.tolist(),
        panoramas=[
            PanoramaOut(index=index, position=p.tolist(), top_view=top.tolist())
            for index, p, top in zip(layout.indices, layout.positions, layout.top_views, strict=True)
        ],
    )


@router.get(
    "/maps/{map_id}/panoramas/{index}.png",
    response_class=FileResponse,
    responses={200: {"content": {"image/png": {}}}, 404: _ERRORS[404], 409: _ERRORS[409], 503: _ERRORS[503]},
    summary="One panorama of the map as a PNG (HEC faces front, right, back, left).",
)
def panorama_png(service: ServiceDep, map_id: str, index: int) -> FileResponse:
    return FileResponse(operations.panorama_file(service, map_id, index), media_type="image/png")


@router.get("/jobs/{job_id}", response_model=JobInfo, responses={404: _ERRORS[404]})
def get_job(service: ServiceDep, job_id: str) -> JobInfo:
    return JobInfo.from_row(operations.get_job(service, job_id))


# --- relocalization --------------------------------------------------------------------------------------
@router.post(
    "/maps/{map_id}/relocalize",
    response_model=RelocalizeResponse,
    responses={s: _ERRORS[s] for s in (404, 409, 413, 422, 503)},
    summary="Camera pose of one query image in the map (robot).",
)
async def relocalize(
    service: ServiceDep,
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
    stream: Annotated[
        str | None,
        Form(
            description=json_part_description(
                StreamIn,
                '{"id": "robot-7", "frame": "000124", "earlier": [{"frame": "000123", "T_ref_camera": '
                "[[...4x4...]]}]}",
            )
        ),
    ] = None,
) -> RelocalizeResponse:
    received = time.perf_counter()
    row = await run_in_threadpool(
        operations.ready_map, service, map_id
    )  # a database query: off the event loop
    query = operations.Query(  # in this order: the image is read only after its JSON parts passed
        camera=parse_camera(camera),
        prior=parse_json_part("prior", prior, PriorIn),
        options=parse_json_part("options", options, RelocalizeOptions) or RelocalizeOptions(),
        stream=parse_json_part("stream", stream, StreamIn),
        data=await image.read(service.settings.max_image_bytes + 1),
    )
    operations.check_query(service, row, query)
    model = (row.feature_model or {}).get("manifest_sha256")  # a replica reloads a map adapted elsewhere
    answer = await operations.relocalize(service, map_id, query, received, model)
    response = RelocalizeResponse.from_result(map_id, answer.result, answer.timings, answer.thresholds)
    response.matches = answer.matches
    response.stream = answer.stream
    service.metrics.observe_relocalization(
        response.status, response.reason, response.timings_ms, response.mode
    )
    return response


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
async def readyz(service: ServiceDep, response: Response) -> Readiness:
    checks = await run_in_threadpool(service.readiness)
    ready = all(value == "ok" for value in checks.values())
    response.status_code = 200 if ready else 503
    return Readiness(ready=ready, checks=checks)


@probes.get(
    "/metrics",
    response_class=Response,
    responses={200: {"content": {CONTENT_TYPE_LATEST: {}}}},
    summary="Prometheus text format.",
)
async def metrics(service: ServiceDep) -> Response:
    body = await run_in_threadpool(service.metrics.render)
    return Response(body, media_type=CONTENT_TYPE_LATEST)
