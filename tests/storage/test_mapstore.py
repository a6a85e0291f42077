"""The S3 map store against a real S3 API (Swift's s3api, tests/s3_server.py): a database put by one data
directory is fetched by another, byte for byte and checked; a new database replaces it in one rename and
keeps the unchanged files; a corrupt object is refused and leaves the copy as it was; deletion removes
every object of the map."""

from __future__ import annotations

import os

import numpy as np
import pytest
from pydantic import ValidationError

from app.settings import Settings
from app.storage.jobs import list_map_files
from app.storage.mapstore import (
    FETCHED_MARKER,
    MapStoreError,
    S3Location,
    S3MapStore,
    SharedDirectoryStore,
    fetch_database,
    get_missing_files,
    publish_database,
    put_files,
)


@pytest.fixture()
def store(s3_store_env):
    os.environ.update({k: v for k, v in s3_store_env.items() if k.startswith("AWS_")})
    s3 = S3MapStore(s3_store_env["LIDAR_RELOC_MAP_STORE"], s3_store_env["LIDAR_RELOC_MAP_STORE_ENDPOINT_URL"])
    s3.ensure_bucket()
    s3.ensure_bucket()  # a second process racing for it: no error
    return s3


def _write_database(map_dir, seed: int, sizes=(10, 200_000, 9_000_000)) -> None:
    rng = np.random.default_rng(seed)
    (map_dir / "db" / "panoramas").mkdir(parents=True, exist_ok=True)
    for k, size in enumerate(sizes):
        (map_dir / "db" / "panoramas" / f"{k:05d}.bin").write_bytes(rng.bytes(size))
    (map_dir / "db" / "manifest.json").write_text('{"files": {}}')


def _tree(root):
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_a_database_fetched_from_the_store_is_the_one_put_and_a_new_one_swaps_in(store, tmp_path):
    built, replica = tmp_path / "worker" / "m1", tmp_path / "replica" / "m1"
    _write_database(built, seed=0)
    records = list_map_files(built)
    publish_database(store, "m1", built, records)
    assert len(store.keys("m1", "blobs/")) == len(records)

    assert fetch_database(store, "m1", replica, records) is True
    assert _tree(replica / "db") == _tree(built / "db")
    assert not fetch_database(store, "m1", replica, records)  # the copy already holds these files
    unchanged = replica / "db" / "panoramas" / "00002.bin"
    inode = unchanged.stat().st_ino

    # An adaptation elsewhere: one file changes, the others stay; the replica swaps the whole tree.
    (built / "db" / "panoramas" / "00001.bin").write_bytes(b"adapted" * 1000)
    new_records = list_map_files(built)
    publish_database(store, "m1", built, new_records)
    assert fetch_database(store, "m1", replica, new_records) is True
    assert _tree(replica / "db") == _tree(built / "db")
    assert unchanged.stat().st_ino == inode  # hard-linked into the new tree, not fetched again
    assert [p.name for p in replica.iterdir() if p.name.startswith(".db")] == []  # no staging left
    assert (replica / FETCHED_MARKER).is_file()


def test_a_corrupt_object_is_refused_and_the_copy_stays_as_it_was(store, tmp_path):
    built, replica = tmp_path / "worker" / "m2", tmp_path / "replica" / "m2"
    _write_database(built, seed=1)
    records = list_map_files(built)
    publish_database(store, "m2", built, records)
    fetch_database(store, "m2", replica, records)
    before = _tree(replica / "db")

    (built / "db" / "panoramas" / "00000.bin").write_bytes(b"0123456789")  # same size, other bytes
    new_records = list_map_files(built)
    changed = next(r for r in new_records if r.path.endswith("00000.bin"))
    key = f"{store.location.prefix}maps/m2/blobs/{changed.sha256}"
    store._s3.put_object(Bucket=store.location.bucket, Key=key, Body=b"9876543210")  # bit rot in the store
    with pytest.raises(
        MapStoreError, match=r"db/panoramas/00000.bin in the map store is 10 bytes with SHA-256"
    ):
        fetch_database(store, "m2", replica, new_records)
    assert _tree(replica / "db") == before
    assert [p.name for p in replica.iterdir() if p.name.startswith(".db")] == []


def test_job_inputs_travel_through_the_store_and_deletion_removes_every_object(store, tmp_path):
    replica, worker = tmp_path / "replica" / "m3", tmp_path / "worker" / "m3"
    (replica / "upload").mkdir(parents=True)
    (replica / "upload" / "cloud.pcd").write_bytes(b"pcd" * 1000)
    (replica / "upload" / "trajectory.txt").write_text("0 0 0 0 0 0 0 1\n")
    put_files(store, "m3", replica, ["upload/cloud.pcd", "upload/trajectory.txt"])
    get_missing_files(store, "m3", worker, ["upload/cloud.pcd", "upload/trajectory.txt"])
    assert _tree(worker) == _tree(replica)
    with pytest.raises(MapStoreError, match="upload/other.pcd is neither here nor in the map store"):
        get_missing_files(store, "m3", worker, ["upload/other.pcd"])

    _write_database(worker, seed=2, sizes=(5,))
    publish_database(store, "m3", worker, list_map_files(worker))
    assert store.delete("m3", "files/upload/") == 2
    assert store.keys("m3", "files/") == [] and len(store.keys("m3")) == 2
    assert store.delete("m3") == 2 and store.keys("m3") == []


def test_the_shared_directory_store_moves_nothing_and_settings_refuse_other_urls(tmp_path):
    shared = SharedDirectoryStore()
    _write_database(tmp_path / "m", seed=3, sizes=(4,))
    assert fetch_database(shared, "m", tmp_path / "other", list_map_files(tmp_path / "m")) is False
    assert not (tmp_path / "other").exists()
    assert S3Location.parse("s3://bucket/a/b/") == S3Location("bucket", "a/b/")
    assert S3Location.parse("s3://bucket") == S3Location("bucket", "")
    with pytest.raises(ValidationError, match="expected s3://bucket"):
        Settings(map_store="https://bucket.example/maps")
