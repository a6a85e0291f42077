"""The scaled deployment on one PostgreSQL database and one map store: API replicas (``serve --no-worker``)
and queue workers (``lidar-reloc worker``), each a real process, killed with SIGKILL where a machine would
die: a worker mid-ingest (the job completes on another worker, no half map is ever served), a replica (the
other keeps answering; restarted, it serves the same maps), a deletion through one replica (404 on the other
at once), two maps ingested at once by two workers, and 16 concurrent clients over both replicas (only 200
and 503 with Retry-After)."""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest
from conftest import STREET_PARAMS
from service_server import OPERATOR_KEY, ROBOT_KEY, ServerProcess, WorkerProcess, service_env
from service_street import QUERY_CAMERA
from test_restart import _answers, _assert_same_answers

from app.api.models import CameraIn
from app.client import LidarRelocClient, ServiceError

# Heartbeats every 0.5 s; a worker silent for 5 s is dead and its job goes back in the queue.
QUEUE_TIMING = {"worker_heartbeat_s": 0.5, "worker_stalled_after_s": 5.0}


def _wait(predicate, timeout_s: float, what: str, poll_s: float = 0.1):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(poll_s)
    raise AssertionError(f"timed out waiting for {what}")


def test_replicas_and_workers_survive_kills_and_share_one_database(seed_map, queries, postgres_url, tmp_path):
    data_dir = tmp_path / "data"
    data_dir.mkdir()
    env = service_env(database_url=postgres_url, **QUEUE_TIMING)
    replicas = [ServerProcess(data_dir, env, extra_args=("--no-worker",)) for _ in range(2)]
    first_worker = WorkerProcess(data_dir, env, "a")
    second_worker = WorkerProcess(data_dir, env, "b")
    third_worker = WorkerProcess(data_dir, env, "c")  # replaces the killed one
    try:
        for replica in replicas:
            replica.start()
        first_worker.start()
        a, b = (LidarRelocClient(r.url, OPERATOR_KEY) for r in replicas)

        # 1. An ingest claimed by the only worker, which is killed mid-build; a second worker finishes it.
        created = a.create_map(
            seed_map.cloud_path,
            seed_map.trajectory_path,
            name="street",
            params={**STREET_PARAMS, "interval_m": 0.5},
        )
        _wait(
            lambda: (j := b.get_job(created.job_id)).state == "running" and j.stage == "panoramas",
            120,
            "the first worker to build panoramas",
        )
        second_worker.start()
        first_worker.kill()
        states = set()
        while (job := b.get_job(created.job_id)).state not in ("succeeded", "failed"):
            states.add((job.state, job.stage))
            with pytest.raises(ServiceError) as not_ready:  # never a half map
                a.relocalize(created.map_id, queries[0][0], seed_map_camera())
            assert (not_ready.value.status, not_ready.value.code) == (409, "map_not_ready")
            time.sleep(0.2)
        assert job.state == "succeeded", f"{job.message}\n{second_worker.log()}"
        assert ("queued", "requeued") in states or any(s == "running" for s, _ in states)
        assert "running it again" in second_worker.log()

        # 1b. Two workers again: two maps ingest at once, one on each.
        third_worker.start()
        pair = [
            a.create_map(
                seed_map.cloud_path, seed_map.trajectory_path, name=f"pair-{i}", params=STREET_PARAMS
            )
            for i in range(2)
        ]
        _wait(
            lambda: all(b.get_job(m.job_id).state == "running" for m in pair),
            120,
            "both ingests to run at the same time",
            poll_s=0.05,
        )
        for m in pair:
            assert b.wait_for_job(m.job_id, timeout_s=300).state == "succeeded"

        # 2. Both replicas answer the same, from the same database and map store.
        answers = _answers(a, created.map_id, queries[:2])
        assert answers[0].status == "localized"
        _assert_same_answers(answers, _answers(b, created.map_id, queries[:2]))

        # 3. A replica killed: the other keeps answering; restarted, it serves the same map.
        replicas[0].kill()
        _assert_same_answers(answers, _answers(b, created.map_id, queries[:2]))
        replicas[0] = ServerProcess(data_dir, env, extra_args=("--no-worker",)).start()
        a = LidarRelocClient(replicas[0].url, OPERATOR_KEY)
        _assert_same_answers(answers, _answers(a, created.map_id, queries[:2]))

        # 4. 16 concurrent clients spread over both replicas: 200 or 503 with Retry-After, nothing else.
        png, _truth = queries[0]
        form = {"camera": CameraIn.from_camera(seed_map_camera()).model_dump_json()}

        def one(k: int) -> tuple[int, str | None]:
            url = f"{replicas[k % 2].url}/v1/maps/{created.map_id}/relocalize"
            response = httpx.post(
                url,
                headers={"Authorization": f"Bearer {ROBOT_KEY}"},
                files={"image": ("q.png", png, "image/png")},
                data=form,
                timeout=120,
            )
            return response.status_code, response.headers.get("retry-after")

        with ThreadPoolExecutor(16) as pool:
            outcomes = list(pool.map(one, range(32)))
        assert {status for status, _ in outcomes} <= {200, 503}, outcomes
        assert all(retry is not None for status, retry in outcomes if status == 503)
        assert any(status == 200 for status, _ in outcomes)

        # 5. Deleted through one replica: gone on the other with the next request.
        a.delete_map(created.map_id)
        with pytest.raises(ServiceError) as gone:
            b.get_map(created.map_id)
        assert gone.value.status == 404
        with pytest.raises(ServiceError) as gone:
            b.relocalize(created.map_id, queries[0][0], seed_map_camera())
        assert gone.value.status == 404
    finally:
        for process in (*replicas, first_worker, second_worker, third_worker):
            process.kill()


def seed_map_camera():
    return QUERY_CAMERA
