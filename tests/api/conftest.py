"""Shared fixtures of the service tests: a street map ingested once through a real server (session scope),
copied into each module's own data directory so that every module starts from the same ready map."""

from __future__ import annotations

import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from service_server import OPERATOR_KEY, ROBOT_KEY, ServerProcess, service_env
from service_street import QUERY_CAMERA, query_pose, write_street

from app.api.models import JobInfo, MapInfo
from app.client import LidarRelocClient, encode_png

QUERY_XS = (3.3, 12.6, 21.1)
MAX_TRANSLATION_ERROR_M = 0.10
MAX_ROTATION_ERROR_DEG = 1.0
# Small but real: 2 m between panoramas on a 28 m trajectory -> 15 panoramas of 320 px faces; two
# candidates matched finely per query (SIFT matching is the slow part of a request).
STREET_PARAMS = {
    "interval_m": 2.0,
    "face_px": 320,
    "max_keypoints_per_face": 512,
    "backend": "sift",
    "retrieval": {"top_k_prime": 2},
}


@dataclass
class SeedMap:
    data_dir: Path  # a stopped server's data directory holding one ready map (copy it, never modify it)
    map_id: str
    job: JobInfo
    info: MapInfo
    progress_seen: list[tuple[str, str | None, float]]  # (state, stage, progress) as polled
    first_answer_timings_ms: dict[str, float]  # the first relocalization after the ingest, same server
    cloud_path: Path
    trajectory_path: Path


@pytest.fixture(scope="session")
def street_files(tmp_path_factory) -> tuple[Path, Path]:
    return write_street(tmp_path_factory.mktemp("street"))


@pytest.fixture(scope="session")
def seed_map(tmp_path_factory, street_files) -> SeedMap:
    """Ingest the street once through HTTP and poll the job; the server is stopped afterwards."""
    data_dir = tmp_path_factory.mktemp("seed") / "data"
    server = ServerProcess(data_dir, service_env()).start()
    try:
        with LidarRelocClient(server.url, OPERATOR_KEY) as client:
            created = client.create_map(*street_files, name="street", params=STREET_PARAMS)
            seen = []
            deadline = time.monotonic() + 300
            while time.monotonic() < deadline:
                job = client.get_job(created.job_id)
                seen.append((job.state, job.stage, job.progress))
                if job.state in ("succeeded", "failed"):
                    break
                time.sleep(0.05)
            info = client.get_map(created.map_id)
            first = {}
            if job.state == "succeeded":  # the ingest loads the map: wait for it without any request
                while time.monotonic() < deadline and "lidar_reloc_maps_loaded 1.0" not in client.metrics():
                    time.sleep(0.05)
                image = np.zeros((QUERY_CAMERA.height, QUERY_CAMERA.width), np.uint8)
                first = client.relocalize(created.map_id, encode_png(image), QUERY_CAMERA).timings_ms
    finally:
        server.stop()
    assert job.state == "succeeded", f"seed ingest failed: {job.message}\n{server.log()}"
    return SeedMap(data_dir, created.map_id, job, info, seen, first, *street_files)


def replace_file(path: Path, data: bytes) -> None:
    """New contents under a new inode (a loaded map's memory-mapped arrays keep the old one)."""
    temporary = path.with_name(path.name + ".tmp")
    temporary.write_bytes(data)
    os.replace(temporary, path)


def copy_data_dir(seed: SeedMap, destination: Path) -> Path:
    target = destination / "data"
    shutil.copytree(seed.data_dir, target, ignore=shutil.ignore_patterns(".lock"))
    return target


@pytest.fixture(scope="session")
def queries(seed_map) -> list[tuple[bytes, np.ndarray]]:
    """(PNG bytes, ground-truth T_map_camera) of perspective renders of the map, at poses between and beside
    the panoramas (none sits on one)."""
    from app.mapdb import MapDatabase

    database = MapDatabase.load(seed_map.data_dir / "maps" / seed_map.map_id / "db")
    rendered = []
    for x in QUERY_XS:
        T_map_camera = query_pose(x)
        image = database.projector().render_perspective(T_map_camera, QUERY_CAMERA).image_u8
        rendered.append((encode_png(image), T_map_camera))
    return rendered


@pytest.fixture(scope="module")
def served(seed_map, tmp_path_factory):
    """A running server over a copy of the seed data directory: (server, seed map)."""
    data_dir = copy_data_dir(seed_map, tmp_path_factory.mktemp("served"))
    server = ServerProcess(data_dir, service_env()).start()
    yield server, seed_map
    server.stop()


@pytest.fixture()
def robot(served):
    with LidarRelocClient(served[0].url, ROBOT_KEY) as client:
        yield client


@pytest.fixture()
def operator(served):
    with LidarRelocClient(served[0].url, OPERATOR_KEY) as client:
        yield client
