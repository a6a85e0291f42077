"""The service on PostgreSQL (a real server, started by the shared ``postgres_url`` fixture): migrations at
start, an ingest through HTTP, answers that survive a restart, a SIGKILL during an ingest that leaves no half
map, deletion. The same story as test_restart.py on SQLite, on the engine a scaled deployment runs."""

from __future__ import annotations

import signal
import time

import pytest
from conftest import MAX_ROTATION_ERROR_DEG, MAX_TRANSLATION_ERROR_M, STREET_PARAMS
from service_server import OPERATOR_KEY, ServerProcess, service_env
from test_restart import _answers, _assert_same_answers, _map_rows, _wait_until_building

from app.client import LidarRelocClient, ServiceError
from app.geometry import pose_error


def test_the_service_on_postgresql_ingests_answers_restarts_and_recovers(
    seed_map, queries, postgres_url, tmp_path
):
    env = service_env(database_url=postgres_url)
    data_dir = tmp_path / "data"

    # 1. An empty database is migrated at start; a map is ingested and answers.
    server = ServerProcess(data_dir, env).start()
    try:
        with LidarRelocClient(server.url, OPERATOR_KEY) as client:
            created = client.create_map(
                seed_map.cloud_path, seed_map.trajectory_path, name="street", params=STREET_PARAMS
            )
            job = client.wait_for_job(created.job_id, timeout_s=300)
            rows_before = _map_rows(client)
            answers = _answers(client, created.map_id, queries[:2])
    finally:
        assert server.stop() in (0, -signal.SIGTERM)
    assert job.state == "succeeded", server.log()
    assert not (data_dir / "lidar_reloc.sqlite3").exists()  # the state is in PostgreSQL
    for answer, (_png, truth) in zip(answers, queries[:2], strict=True):
        assert answer.status == "localized"
        t_err, r_err = pose_error(answer.T_map_camera(), truth)
        assert t_err < MAX_TRANSLATION_ERROR_M and r_err < MAX_ROTATION_ERROR_DEG

    # 2. Restarted on the same database: the same maps and answers. Then an ingest killed mid-build.
    server = ServerProcess(data_dir, env).start()
    try:
        with LidarRelocClient(server.url, OPERATOR_KEY) as client:
            assert _map_rows(client) == rows_before
            _assert_same_answers(answers, _answers(client, created.map_id, queries[:2]))
            killed = client.create_map(
                seed_map.cloud_path,
                seed_map.trajectory_path,
                name="killed",
                params={**STREET_PARAMS, "interval_m": 0.25},
            )
            _wait_until_building(client, killed.job_id)
    finally:
        server.kill()

    # 3. After the kill: the job failed, its map is not served and left no files; the ready map as before.
    server = ServerProcess(data_dir, env).start()
    try:
        with LidarRelocClient(server.url, OPERATOR_KEY) as client:
            job = client.get_job(killed.job_id)
            assert (job.state, job.message) == (
                "failed",
                "interrupted: the service stopped while the job was running",
            )
            assert client.get_map(killed.map_id).status == "failed"
            assert not (data_dir / "maps" / killed.map_id).exists()
            _assert_same_answers(answers, _answers(client, created.map_id, queries[:2]))
            client.delete_map(created.map_id)
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline and any(m.id == created.map_id for m in client.list_maps()):
                time.sleep(0.05)
            with pytest.raises(ServiceError) as gone:
                client.get_map(created.map_id)
    finally:
        server.stop()
    assert gone.value.status == 404
