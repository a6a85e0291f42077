"""Persistence: a restarted service serves every ready map exactly as before; a service killed (SIGKILL)
during an ingest leaves no half map: at restart the job is failed, its files gone, the other maps intact."""

from __future__ import annotations

import signal
import time

import pytest
from conftest import STREET_PARAMS, copy_data_dir
from service_server import OPERATOR_KEY, ROBOT_KEY, ServerProcess, service_env
from service_street import QUERY_CAMERA, street_trajectory

from app.client import LidarRelocClient, ServiceError
from app.io.trajectory import write_tum


def _answers(client: LidarRelocClient, map_id: str, queries) -> list:
    return [client.relocalize(map_id, png, QUERY_CAMERA) for png, _truth in queries]


def _same_answers(before: list, after: list) -> None:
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


def test_restart_serves_every_ready_map_as_before_and_delete_removes_one(seed_map, queries, tmp_path):
    data_dir = copy_data_dir(seed_map, tmp_path)
    server = ServerProcess(data_dir, service_env()).start()
    try:
        with LidarRelocClient(server.url, OPERATOR_KEY) as client:
            # A second, smaller map from the first 6 m of the same street.
            second_trajectory = tmp_path / "second.tum"
            write_tum(second_trajectory, street_trajectory(start_m=0.0, stop_m=6.0))
            created = client.create_map(
                seed_map.cloud_path, second_trajectory, name="second", params=STREET_PARAMS
            )
            client.wait_for_job(created.job_id, timeout_s=300)
            rows_before = _map_rows(client)
            answers_before = {m: _answers(client, m, queries[:2]) for m in (seed_map.map_id, created.map_id)}
    finally:
        assert server.stop() in (0, -signal.SIGTERM)  # uvicorn re-raises the signal after a clean shutdown
    assert answers_before[seed_map.map_id][0].status == "localized"

    restarted = ServerProcess(data_dir, service_env()).start()
    try:
        with LidarRelocClient(restarted.url, OPERATOR_KEY) as client:
            assert _map_rows(client) == rows_before
            for map_id, before in answers_before.items():
                _same_answers(before, _answers(client, map_id, queries[:2]))
            client.delete_map(created.map_id)
            with pytest.raises(ServiceError) as gone:
                client.relocalize(created.map_id, queries[0][0], QUERY_CAMERA)
            assert gone.value.status == 404
            assert not (data_dir / "maps" / created.map_id).exists()
            assert [m.id for m in client.list_maps()] == [seed_map.map_id]
            _same_answers(answers_before[seed_map.map_id], _answers(client, seed_map.map_id, queries[:2]))
    finally:
        restarted.stop()


def _wait_until_building(client: LidarRelocClient, job_id: str, timeout_s: float = 120.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        job = client.get_job(job_id)
        if job.state == "running" and job.stage == "panoramas":
            return job
        assert job.state in ("queued", "running"), job
        time.sleep(0.02)
    raise AssertionError(f"job {job_id} never reached the panorama stage")


def test_sigkill_during_ingest_leaves_no_half_map(seed_map, queries, tmp_path):
    data_dir = copy_data_dir(seed_map, tmp_path)
    server = ServerProcess(data_dir, service_env()).start()
    # Panoramas every 0.25 m: a build that takes far longer than the moment it is killed at.
    long_params = {**STREET_PARAMS, "interval_m": 0.25}
    try:
        with LidarRelocClient(server.url, OPERATOR_KEY) as client:
            answers_before = _answers(client, seed_map.map_id, queries)
            running = client.create_map(
                seed_map.cloud_path, seed_map.trajectory_path, name="killed", params=long_params
            )
            queued = client.create_map(
                seed_map.cloud_path, seed_map.trajectory_path, name="queued", params=long_params
            )
            _wait_until_building(client, running.job_id)
            assert client.get_job(queued.job_id).state == "queued"  # one ingest worker: the second waits
            with LidarRelocClient(server.url, ROBOT_KEY) as robot, pytest.raises(ServiceError) as not_ready:
                robot.relocalize(running.map_id, queries[0][0], QUERY_CAMERA)
            still_ingesting = client.get_map(running.map_id).status == "ingesting"
        if still_ingesting:
            assert (not_ready.value.status, not_ready.value.code) == (409, "map_not_ready")
    finally:
        server.kill()
    # What the killed process left behind: the uploads and the build's hidden staging directory.
    leftovers = sorted(p.name for p in (data_dir / "maps" / running.map_id).iterdir())
    assert "upload" in leftovers and any(name.startswith(".db.tmp-") for name in leftovers), leftovers
    assert not (data_dir / "maps" / running.map_id / "db").exists()

    restarted = ServerProcess(data_dir, service_env()).start()
    try:
        with LidarRelocClient(restarted.url, OPERATOR_KEY) as client:
            for created, was in ((running, "running"), (queued, "queued")):
                job = client.get_job(created.job_id)
                assert (
                    job.state == "failed"
                    and job.message == f"interrupted: the service stopped while the job was {was}"
                )
                assert job.finished_at is not None
                info = client.get_map(created.map_id)
                assert info.status == "failed" and info.n_panoramas is None
                assert not (data_dir / "maps" / created.map_id).exists()
            assert sorted(p.name for p in (data_dir / "maps").iterdir()) == [seed_map.map_id]
            _same_answers(answers_before, _answers(client, seed_map.map_id, queries))
            assert 'lidar_reloc_ingest_jobs{state="failed"} 2.0' in client.metrics()
            # The failed maps can be deleted; the ready one stays.
            client.delete_map(running.map_id)
            client.delete_map(queued.map_id)
            assert [m.id for m in client.list_maps()] == [seed_map.map_id]
    finally:
        restarted.stop()
