"""The scaled deployment on one PostgreSQL database and one map store: API replicas (``serve --no-worker``)
and queue workers (``lidar-reloc worker``), each a real process, killed with SIGKILL where a machine would
die: a worker mid-ingest (the job completes on another worker, no half map is ever served), a replica (the
other keeps answering; restarted, it serves the same maps), a deletion through one replica (404 on the other
at once), two maps ingested at once by two workers, and 16 concurrent clients over both replicas (only 200
and 503 with Retry-After); and a map adapted through one replica is served with its new model by the
other, which had it loaded with the old one."""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np
import pytest
from conftest import STREET_PARAMS
from service_server import OPERATOR_KEY, ROBOT_KEY, ServerProcess, WorkerProcess, service_env
from service_street import QUERY_CAMERA, write_street
from test_adaptation import MAPPING_XS, QUERY_X, XFEAT_PARAMS, _renders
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


def ingest_with_its_worker_killed(a, b, seed_map, query_png, first_worker, second_worker):
    """Ingest through replica a; first_worker (running) is killed mid-build and second_worker (started
    then) finishes the job. Meanwhile requests for the map through replica b are refused as not ready, or,
    where the job finished between two requests, answered from the whole map: never a half map."""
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
        try:
            answer = b.relocalize(created.map_id, query_png, QUERY_CAMERA)
        except ServiceError as exc:
            assert (exc.status, exc.code) == (409, "map_not_ready")
        else:
            assert b.get_job(created.job_id).state == "succeeded" and answer.status == "localized"
        time.sleep(0.2)
    assert job.state == "succeeded", f"{job.message}\n{second_worker.log()}"
    assert ("queued", "requeued") in states or any(s == "running" for s, _ in states)
    assert "running it again" in second_worker.log_path.read_text()  # the whole log, not its tail
    return created


def adapt_through_one_replica(a, b, fresh_replica, map_id: str, map_data_dir: Path, worker) -> None:
    """Replica b has the map loaded with its current model; an adaptation posted to replica a (stand-in
    trainer: the bundled weights) changes the model; b's next answer is the new model's, exactly what
    ``fresh_replica``, started afterwards, answers. ``map_data_dir``: a data directory holding the map."""
    current = b.get_map(map_id).feature_model
    ((query, _truth),) = _renders(map_data_dir, map_id, [QUERY_X])
    before = b.relocalize(map_id, query, QUERY_CAMERA)  # b loads the map
    views = _renders(map_data_dir, map_id, MAPPING_XS)
    images, poses = [v[0] for v in views], np.stack([v[1] for v in views])
    job = a.adapt_map(map_id, images, poses, QUERY_CAMERA, params={"iterations": 3})
    assert b.wait_for_job(job.job_id, timeout_s=300).state == "succeeded", worker.log()
    adapted = b.get_map(map_id).feature_model
    assert adapted["manifest_sha256"] != (current or {}).get("manifest_sha256")
    after = b.relocalize(map_id, query, QUERY_CAMERA)
    fresh = LidarRelocClient(fresh_replica.start().url, OPERATOR_KEY)
    _assert_same_answers([after], [fresh.relocalize(map_id, query, QUERY_CAMERA)])
    assert (after.inliers, after.n_correspondences) != (before.inliers, before.n_correspondences)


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
        created = ingest_with_its_worker_killed(a, b, seed_map, queries[0][0], first_worker, second_worker)

        # 1b. Two workers again: two maps ingest at once, one on each.
        third_worker.start()
        # Both workers listening first: one street ingest takes a few seconds, as long as a worker's start.
        _wait(lambda: "Starting worker on queues" in third_worker.log(), 120, "the third worker to listen")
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


def test_a_map_adapted_through_one_replica_is_served_with_its_new_model_by_the_other(postgres_url, tmp_path):
    """Replica b has the map loaded with the general model; an adaptation posted to replica a and run by a
    worker (stand-in trainer: the bundled weights) changes the map's model; b's next answer is the new
    model's, exactly what a replica started afterwards answers."""
    worker_script = Path(__file__).with_name("adaptation_worker.py")
    data_dir = tmp_path / "data"
    data_dir.mkdir()
    cloud, trajectory = write_street(tmp_path / "street")
    env = service_env(database_url=postgres_url, backend="xfeat", feature_model="general", **QUEUE_TIMING)
    replicas = [ServerProcess(data_dir, env, extra_args=("--no-worker",)) for _ in range(3)]
    worker = WorkerProcess(data_dir, env, "adapt", script=worker_script)
    try:
        for replica in replicas[:2]:
            replica.start()
        worker.start()
        a, b = (LidarRelocClient(r.url, OPERATOR_KEY) for r in replicas[:2])
        created = a.create_map(cloud, trajectory, name="street-xfeat", params=XFEAT_PARAMS)
        assert b.wait_for_job(created.job_id, timeout_s=300).state == "succeeded", worker.log()
        adapt_through_one_replica(a, b, replicas[2], created.map_id, data_dir, worker)
    finally:
        for process in (*replicas, worker):
            process.kill()


def seed_map_camera():
    return QUERY_CAMERA
