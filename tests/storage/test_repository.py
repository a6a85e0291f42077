"""Service database: Alembic builds exactly the models' schema, SQLite pragmas, the job state machine,
atomic map completion, crash recovery of interrupted ingests."""

from __future__ import annotations

import pytest
import sqlalchemy as sa
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext

from app.storage.db import Base, JobState, MapStatus, make_engine, schema_is_current, upgrade_database
from app.storage.jobs import IngestWorker
from app.storage.repository import (
    FileRecord,
    IngestSummary,
    InvalidTransition,
    PanoramaRecord,
    Repository,
)


@pytest.fixture()
def repository(database_url):
    engine = make_engine(database_url)
    upgrade_database(engine)
    yield Repository(engine)
    engine.dispose()


def _panorama(k: int) -> PanoramaRecord:
    return PanoramaRecord(k, (float(k), 0.0, 1.5), (0.0, 0.0, 0.0, 1.0), f"panoramas/{k:05d}.png")


def test_alembic_head_matches_the_models(database_url):
    engine = make_engine(database_url)
    assert not schema_is_current(engine)
    upgrade_database(engine)
    assert schema_is_current(engine)
    with engine.connect() as connection:
        differences = compare_metadata(MigrationContext.configure(connection), Base.metadata)
    assert differences == []
    upgrade_database(engine)  # idempotent: a second start-up changes nothing
    assert schema_is_current(engine)
    engine.dispose()


def test_sqlite_runs_in_wal_mode_with_busy_timeout_and_foreign_keys(tmp_path):
    engine = make_engine(f"sqlite:///{tmp_path / 'pragmas.sqlite3'}")
    with engine.connect() as connection:
        assert connection.execute(sa.text("PRAGMA journal_mode")).scalar() == "wal"
        assert connection.execute(sa.text("PRAGMA busy_timeout")).scalar() >= 1000
        assert connection.execute(sa.text("PRAGMA foreign_keys")).scalar() == 1
    engine.dispose()


def test_job_state_machine_and_ready_map(repository):
    map_row, job = repository.create_map_with_job("street", "sift", {"interval_m": 2.0})
    assert (map_row.status, job.state) == (MapStatus.ingesting.value, JobState.queued.value)
    with pytest.raises(InvalidTransition):
        repository.complete_ingest(job.id, IngestSummary(1, 1, {}), [], [])  # queued cannot succeed
    repository.start_job(job.id)
    with pytest.raises(InvalidTransition):
        repository.start_job(job.id)  # running cannot start again
    repository.update_progress(job.id, "panoramas", 1.7)
    assert repository.get_job(job.id).progress == 1.0  # clamped to 0..1
    assert repository.get_map(map_row.id).status == MapStatus.ingesting.value
    repository.complete_ingest(
        job.id,
        IngestSummary(1234, 3, {"min": [0, 0, 0], "max": [1, 1, 1]}),
        [_panorama(k) for k in range(3)],
        [FileRecord("db/manifest.json", 10, "0" * 64)],
    )
    done, ready = repository.get_job(job.id), repository.get_map(map_row.id)
    assert (done.state, done.progress, ready.status) == ("succeeded", 1.0, "ready")
    assert (ready.n_points, ready.n_panoramas) == (1234, 3)
    assert [p.index for p in repository.panoramas(map_row.id)] == [0, 1, 2]
    assert repository.panorama(map_row.id, 1).x == 1.0
    with pytest.raises(InvalidTransition):
        repository.fail_job(job.id, "too late")  # succeeded is final
    repository.update_progress(job.id, "late", 0.1)  # ignored once finished
    assert repository.get_job(job.id).stage == "done"


def test_failed_job_fails_its_map_and_delete_cascades(repository):
    map_row, job = repository.create_map_with_job("bad", "sift", {})
    repository.fail_job(job.id, "invalid_point_cloud: empty")
    assert repository.get_map(map_row.id).status == MapStatus.failed.value
    assert repository.get_map(map_row.id).message == "invalid_point_cloud: empty"
    _other, other_job = repository.create_map_with_job("other", "sift", {})
    repository.delete_map(map_row.id)
    assert repository.get_map(map_row.id) is None and repository.get_job(job.id) is None
    assert repository.get_job(other_job.id) is not None
    assert repository.job_counts() == {"queued": 1, "running": 0, "succeeded": 0, "failed": 0}


def test_recover_fails_interrupted_jobs_and_removes_their_files(repository, tmp_path):
    data_dir = tmp_path / "data"
    worker = IngestWorker(repository, data_dir)
    ready, ready_job = repository.create_map_with_job("ready", "sift", {})
    repository.start_job(ready_job.id)
    repository.complete_ingest(ready_job.id, IngestSummary(1, 1, {}), [_panorama(0)], [])
    running, running_job = repository.create_map_with_job("running", "sift", {})
    repository.start_job(running_job.id)
    queued, queued_job = repository.create_map_with_job("queued", "sift", {})
    for map_id in (ready.id, running.id, queued.id, "orphan-upload"):
        (worker.map_dir(map_id) / "db").mkdir(parents=True)
        (worker.map_dir(map_id) / "db" / "part.npy").write_bytes(b"x" * 10)
    (worker.map_dir(running.id) / ".db.tmp-1234").mkdir()

    failed = worker.recover()

    assert set(failed) == {running_job.id, queued_job.id}
    for job_id in failed:
        job = repository.get_job(job_id)
        assert job.state == "failed" and job.message.startswith("interrupted")
    assert repository.get_map(running.id).status == "failed"
    assert repository.get_map(queued.id).status == "failed"
    assert not worker.map_dir(running.id).exists() and not worker.map_dir(queued.id).exists()
    assert not worker.map_dir("orphan-upload").exists()
    assert (worker.map_dir(ready.id) / "db" / "part.npy").read_bytes() == b"x" * 10
    assert repository.get_map(ready.id).status == "ready"
    assert worker.recover() == []  # nothing left to recover
    worker.shutdown()


def test_a_running_job_can_be_requeued_once_its_worker_died(repository):
    _map_row, job = repository.create_map_with_job("street", "sift", {})
    repository.start_job(job.id)
    repository.update_progress(job.id, "panoramas", 0.4)
    requeued = repository.requeue_job(job.id, "its worker stopped; running again")
    assert (requeued.state, requeued.stage, requeued.progress) == (JobState.queued.value, "requeued", 0.0)
    assert repository.start_job(job.id).state == JobState.running.value  # and runs again from the start
    repository.fail_job(job.id, "x")
    with pytest.raises(InvalidTransition):
        repository.requeue_job(job.id, "a finished job is never run again")
