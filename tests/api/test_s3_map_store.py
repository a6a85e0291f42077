"""The scaled deployment with an S3 map store: API replicas and queue workers that share nothing but
PostgreSQL and the bucket (each its own data directory, as on separate hosts), on a real S3 API (Swift's
s3api, tests/s3_server.py). A worker killed mid-ingest: the other worker, which never saw the upload,
fetches it from the store and completes the job, and no half map is served; both replicas answer the same
from copies they fetched; a deletion through one replica is a 404 on the other and leaves no object; an
adaptation run by a worker that never held the map reaches a replica that had the old model loaded."""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest
from service_server import OPERATOR_KEY, ServerProcess, WorkerProcess, service_env
from service_street import QUERY_CAMERA, write_street
from test_adaptation import XFEAT_PARAMS
from test_restart import _answers, _assert_same_answers
from test_scaled_service import QUEUE_TIMING, _wait, adapt_through_one_replica, ingest_with_its_worker_killed

from app.client import LidarRelocClient, ServiceError
from app.storage.jobs import list_map_files
from app.storage.mapstore import S3MapStore


def _host(tmp_path: Path, name: str) -> Path:
    """The data directory of one "host": nothing in it is seen by the others."""
    data_dir = tmp_path / name / "data"
    data_dir.mkdir(parents=True)
    return data_dir


def _store(env: dict[str, str]) -> S3MapStore:
    """The test's own view of the bucket (to list what the service left in it)."""
    import boto3
    from botocore.config import Config

    client = boto3.client(
        "s3",
        endpoint_url=env["LIDAR_RELOC_MAP_STORE_ENDPOINT_URL"],
        aws_access_key_id=env["AWS_ACCESS_KEY_ID"],
        aws_secret_access_key=env["AWS_SECRET_ACCESS_KEY"],
        region_name="us-east-1",
        config=Config(s3={"addressing_style": "path"}),
    )
    return S3MapStore(env["LIDAR_RELOC_MAP_STORE"], client=client)


def test_replicas_and_workers_sharing_only_postgresql_and_s3(
    seed_map, queries, postgres_url, s3_store_env, tmp_path
):
    env = {**service_env(database_url=postgres_url, **QUEUE_TIMING), **s3_store_env}
    store = _store(s3_store_env)
    replicas = [
        ServerProcess(_host(tmp_path, f"replica-{k}"), env, extra_args=("--no-worker",)) for k in "ab"
    ]
    first_worker = WorkerProcess(_host(tmp_path, "worker-1"), env, "1")
    second_worker = WorkerProcess(_host(tmp_path, "worker-2"), env, "2")
    try:
        for replica in replicas:
            replica.start()
        first_worker.start()
        a, b = (LidarRelocClient(r.url, OPERATOR_KEY) for r in replicas)
        created = ingest_with_its_worker_killed(a, b, seed_map, queries[0][0], first_worker, second_worker)
        map_id = created.map_id
        # The second worker read the upload from the store: the replica kept no copy, the worker had none.
        assert not (replicas[0].data_dir / "maps" / map_id / "upload").exists()
        assert (second_worker.data_dir / "maps" / map_id / "db" / "manifest.json").is_file()
        # The inputs go once the map is published (right after: a worker dying before keeps them to rerun).
        _wait(lambda: store.keys(map_id, "files/upload/") == [], 30, "the stored upload to be removed")

        # Both replicas fetch the map from the store and answer as one.
        answers = _answers(a, map_id, queries[:2])
        assert answers[0].status == "localized"
        _assert_same_answers(answers, _answers(b, map_id, queries[:2]))
        for replica in replicas:
            assert (replica.data_dir / "maps" / map_id / "db" / "manifest.json").is_file()
        built = list_map_files(second_worker.data_dir / "maps" / map_id)
        assert sorted(store.keys(map_id, "blobs/")) == sorted(
            {f"{store.location.prefix}maps/{map_id}/blobs/{r.sha256}" for r in built}
        )
        # A preview the replica never had: fetched from the store, the worker's bytes.
        preview = second_worker.data_dir / "maps" / map_id / "panoramas" / "00000.png"
        assert b.panorama_png(map_id, 0) == preview.read_bytes()

        # Deleted through one replica: a 404 on the other, and nothing of it left in the store.
        a.delete_map(map_id)
        with pytest.raises(ServiceError) as gone:
            b.relocalize(map_id, queries[0][0], QUERY_CAMERA)
        assert gone.value.status == 404
        assert store.keys(map_id) == []
        assert not (replicas[0].data_dir / "maps" / map_id).exists()
    finally:
        for process in (*replicas, first_worker, second_worker):
            process.kill()


def test_an_adaptation_through_s3_reaches_a_replica_with_the_old_model_loaded(
    postgres_url, s3_store_env, tmp_path
):
    """Replica b has the map loaded with the general model; an adaptation posted to replica a is run by a
    worker that never held the map (it fetches the database and the images from the store); b's next
    answer is the new model's, exactly what a replica started afterwards on an empty disk answers."""
    worker_script = Path(__file__).with_name("adaptation_worker.py")
    cloud, trajectory = write_street(tmp_path / "street")
    env = {
        **service_env(database_url=postgres_url, backend="xfeat", feature_model="general", **QUEUE_TIMING),
        **s3_store_env,
    }
    replicas = [
        ServerProcess(_host(tmp_path, f"replica-{k}"), env, extra_args=("--no-worker",)) for k in "abc"
    ]
    ingester = WorkerProcess(_host(tmp_path, "worker-1"), env, "1", script=worker_script)
    adapter = WorkerProcess(_host(tmp_path, "worker-2"), env, "2", script=worker_script)
    try:
        for replica in replicas[:2]:
            replica.start()
        ingester.start()
        a, b = (LidarRelocClient(r.url, OPERATOR_KEY) for r in replicas[:2])
        created = a.create_map(cloud, trajectory, name="street-xfeat", params=XFEAT_PARAMS)
        assert b.wait_for_job(created.job_id, timeout_s=300).state == "succeeded", ingester.log()
        ingester.kill()  # the adaptation goes to a worker with an empty data directory
        adapter.start()
        adapt_through_one_replica(a, b, replicas[2], created.map_id, ingester.data_dir, adapter)
        # the database it never held (the whole log: log() is its tail, and procrastinate is verbose)
        assert "files fetched from the map store" in adapter.log_path.read_text()
    finally:
        for process in (*replicas, ingester, adapter):
            process.kill()


def test_a_replica_drops_its_copies_of_maps_deleted_elsewhere(s3_store_env, tmp_path, monkeypatch):
    """Maps deleted through another replica leave this one's copy behind: maintenance removes a copy
    without a map row once nothing in it changed for a while, never an upload still being written."""
    from app.api.service import Service
    from app.settings import load_settings
    from app.storage.db import upgrade_database

    for key, value in {**s3_store_env, "LIDAR_RELOC_BACKEND": "sift"}.items():
        monkeypatch.setenv(key, value)
    settings = load_settings(data_dir=tmp_path / "data")
    settings.maps_dir.mkdir(parents=True)
    service = Service(settings)  # not started: the pass is called here, not by the maintenance thread
    upgrade_database(service.engine)
    try:
        stale, uploading = settings.maps_dir / "deleted-elsewhere", settings.maps_dir / "uploading"
        (stale / "db").mkdir(parents=True)
        (stale / "db" / "manifest.json").write_text("{}")
        an_hour_ago = time.time() - 3600
        for path in (stale / "db" / "manifest.json", stale / "db", stale):
            os.utime(path, (an_hour_ago, an_hour_ago))
        (uploading / "upload").mkdir(parents=True)
        (uploading / "upload" / "cloud.pcd").write_bytes(b"still arriving")
        assert service.remove_deleted_copies(min_age_s=600) == ["deleted-elsewhere"]
        assert not stale.exists() and uploading.exists()
        assert service.remove_deleted_copies(min_age_s=0) == ["uploading"]  # once it stopped changing
    finally:
        service.engine.dispose()


def test_an_unreachable_store_is_named_to_the_client_without_its_address(tmp_path, caplog):
    """The registry's answer when the bucket cannot be reached: the map and what failed, while the
    endpoint and the client library's error go to the log only (clients see no server internals)."""
    import boto3
    from botocore.config import Config

    from app.api.registry import MapRegistry
    from app.storage.mapstore import MapStoreError
    from app.storage.repository import FileRecord

    class MapRows:  # the two repository reads a load makes before it opens the files
        def map_files(self, _map_id):
            return [FileRecord("db/manifest.json", 2, "0" * 64)]

        def get_map(self, _map_id):
            return None

    client = boto3.client(
        "s3",
        endpoint_url="http://127.0.0.1:9",  # the discard port: nothing listens
        aws_access_key_id="k",
        aws_secret_access_key="s",
        region_name="us-east-1",
        config=Config(connect_timeout=1, retries={"max_attempts": 0}),
    )
    registry = MapRegistry(MapRows(), tmp_path, capacity=1, store=S3MapStore("s3://maps", client=client))
    with pytest.raises(MapStoreError) as refused:
        registry.get("m1")
    assert str(refused.value) == (
        "map m1: its files could not be fetched from the map store (the service log has why)"
    )
    assert "127.0.0.1:9" in caplog.text and "127.0.0.1" not in str(refused.value)
    assert not (tmp_path / "maps" / "m1" / "db").exists()
