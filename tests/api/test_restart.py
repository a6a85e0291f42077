"""Persistence through the service's life: a gracefully restarted service serves every ready map exactly as
before; a service killed (SIGKILL) during an ingest leaves no half map (at restart the running and queued
jobs are failed, their files gone, the other maps answer exactly as before); a map whose files were damaged
on disk is refused with 503, not half-served. One data directory, three server processes."""

from __future__ import annotations

import signal
import time

import pytest
from conftest import STREET_PARAMS, copy_data_dir
from service_server import OPERATOR_KEY, ServerProcess, service_env
from service_street import QUERY_CAMERA, street_trajectory

from app.client import LidarRelocClient, ServiceError
from app.io.trajectory import write_tum


def _answers(client: LidarRelocClient, map_id: str, queries) -> list:
    return [client.relocalize(map_id, png, QUERY_CAMERA) for png, _truth in queries]


def _assert_same_answers(before: list, after: list) -> None:
    for old, new in zip(before, after, strict=True):
        assert (new.status, new.inliers, new.n_correspondences) == (
            old.status,
            old.inliers,
            old.n_correspondences,
        )
        assert new.pose == old.pose
        assert [c.panorama_id for c in new.candidates] == [c.panorama_id for c in old.candidates]


def _map_rows(client: LidarRelocClient) -> list[tuple]:
    return [
        (m.id, m.name, m.status, m.n_points, m.n_panoramas, m.ready_at, m.job_id) for m in client.list_maps()
    ]


def _wait_until_building(client: LidarRelocClient, job_id: str, timeout_s: float = 120.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        job = client.get_job(job_id)
        if job.state == "running" and job.stage == "panoramas":
            return job
        assert job.state in ("queued", "running"), job
        time.sleep(0.02)
    raise AssertionError(f"job {job_id} never reached the panorama stage")


def test_restart_kill_during_ingest_and_damaged_files(seed_map, queries, tmp_path):
    data_dir = copy_data_dir(seed_map, tmp_path)
    maps_dir = data_dir / "maps"
    second_trajectory = tmp_path / "second.tum"
    write_tum(second_trajectory, street_trajectory(start_m=0.0, stop_m=6.0))  # the first 6 m: 3 panoramas

    # 1. A second map next to the seed one; answers of both; graceful stop (SIGTERM).
    server = ServerProcess(data_dir, service_env()).start()
    try:
        with LidarRelocClient(server.url, OPERATOR_KEY) as client:
            second = client.create_map(
                seed_map.cloud_path, second_trajectory, name="second", params=STREET_PARAMS
            )
            client.wait_for_job(second.job_id, timeout_s=300)
            rows_before = _map_rows(client)
            answers = {m: _answers(client, m, queries[:2]) for m in (seed_map.map_id, second.map_id)}
    finally:
        assert server.stop() in (0, -signal.SIGTERM)  # uvicorn re-raises the signal after a clean shutdown
    assert answers[seed_map.map_id][0].status == "localized" and len(rows_before) == 2

    # 2. Restarted: every ready map as before. Then an ingest killed mid-build, with another one queued.
    long_params = {**STREET_PARAMS, "interval_m": 0.25}  # a build far longer than the moment it is killed at
    server = ServerProcess(data_dir, service_env()).start()
    try:
        with LidarRelocClient(server.url, OPERATOR_KEY) as client:
            assert _map_rows(client) == rows_before
            for map_id, before in answers.items():
                _assert_same_answers(before, _answers(client, map_id, queries[:2]))
            running = client.create_map(
                seed_map.cloud_path, seed_map.trajectory_path, name="killed", params=long_params
            )
            queued = client.create_map(
                seed_map.cloud_path, seed_map.trajectory_path, name="queued", params=long_params
            )
            _wait_until_building(client, running.job_id)
            assert client.get_job(queued.job_id).state == "queued"  # one ingest worker: the second waits
            with pytest.raises(ServiceError) as not_ready:
                client.relocalize(running.map_id, queries[0][0], QUERY_CAMERA)
            with pytest.raises(ServiceError) as busy:
                client.delete_map(running.map_id)
            still_ingesting = client.get_map(running.map_id).status == "ingesting"
    finally:
        server.kill()
    assert still_ingesting, "the ingest finished before the kill: make the long build longer"
    assert (not_ready.value.status, not_ready.value.code) == (409, "map_not_ready")
    assert (busy.value.status, busy.value.code) == (409, "map_busy")
    # What the killed process left behind: the uploads and the build's hidden staging directory.
    leftovers = sorted(p.name for p in (maps_dir / running.map_id).iterdir())
    assert "upload" in leftovers and any(name.startswith(".db.tmp-") for name in leftovers), leftovers
    assert not (maps_dir / running.map_id / "db").exists()

    # 3. Restarted after the kill: both jobs failed, their files gone, the ready maps as before.
    server = ServerProcess(data_dir, service_env()).start()
    try:
        with LidarRelocClient(server.url, OPERATOR_KEY) as client:
            for created, was in ((running, "running"), (queued, "queued")):
                job = client.get_job(created.job_id)
                assert (job.state, job.message) == (
                    "failed",
                    f"interrupted: the service stopped while the job was {was}",
                )
                assert job.finished_at is not None
                info = client.get_map(created.map_id)
                assert info.status == "failed" and info.n_panoramas is None
            assert sorted(p.name for p in maps_dir.iterdir()) == sorted([seed_map.map_id, second.map_id])
            assert 'lidar_reloc_ingest_jobs{state="failed"} 2.0' in client.metrics()
            _assert_same_answers(answers[seed_map.map_id], _answers(client, seed_map.map_id, queries[:2]))

            # 4. Damaged files of a map not yet loaded by this process: refused, never half-served.
            descriptors = maps_dir / second.map_id / "db" / "features" / "descriptors.npy"
            descriptors.write_bytes(descriptors.read_bytes()[:-4096])  # a disk that lost the end of a file
            with pytest.raises(ServiceError) as refused:
                client.relocalize(second.map_id, queries[0][0], QUERY_CAMERA)
            assert (refused.value.status, refused.value.code) == (503, "map_unavailable")
            assert "db/features/descriptors.npy" in refused.value.message
            assert client.readiness().ready  # the service itself is fine, and so is the other map
            _assert_same_answers(answers[seed_map.map_id][:1], _answers(client, seed_map.map_id, queries[:1]))

            # 5. Deleting maps removes rows and files; the ready seed map stays.
            for map_id in (running.map_id, queued.map_id, second.map_id):
                client.delete_map(map_id)
            with pytest.raises(ServiceError) as gone:
                client.relocalize(second.map_id, queries[0][0], QUERY_CAMERA)
            assert gone.value.status == 404
            assert [m.id for m in client.list_maps()] == [seed_map.map_id]
            assert sorted(p.name for p in maps_dir.iterdir()) == [seed_map.map_id]
    finally:
        server.stop()
