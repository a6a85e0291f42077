"""Job requests survive the job queue's JSON, and a job handed over twice runs once."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from app.config import AdaptationConfig
from app.io.types import PinholeCamera
from app.storage.db import JobState, make_engine, upgrade_database
from app.storage.jobs import AdaptationRequest, IngestRequest, IngestWorker
from app.storage.queue import libpq_conninfo, request_from_payload, request_to_payload
from app.storage.repository import Repository


def test_requests_round_trip_through_json():
    ingest = IngestRequest("j1", "m1", Path("/d/cloud.pcd"), Path("/d/t.tum"), {"interval_m": 2.0}, "sift")
    adapt = AdaptationRequest(
        "j2",
        "m2",
        Path("/d/work"),
        (Path("/d/a.png"), Path("/d/b.png")),
        np.stack([np.eye(4), np.eye(4) * 2.0]),
        PinholeCamera(640, 480, 500.0, 501.0, 320.0, 240.0),
        AdaptationConfig(iterations=7, augment=0.25),
    )
    self_labelled = AdaptationRequest(
        "j3",
        "m3",
        Path("/d/work3"),
        (Path("/d/a.png"),),
        np.eye(4)[None],
        PinholeCamera(640, 480, 500.0, 501.0, 320.0, 240.0),
        AdaptationConfig(poses="odometry", label_min_inliers=90, label_prior_radius_m=7.5),
        np.array([[1.0, 2.0, 3.5]]),
    )
    for request in (ingest, adapt, self_labelled):
        back = request_from_payload(json.loads(json.dumps(request_to_payload(request))))
        assert type(back) is type(request)
        for name in request.__dataclass_fields__:
            before, after = getattr(request, name), getattr(back, name)
            if isinstance(before, np.ndarray):
                np.testing.assert_array_equal(after, before)
            else:
                assert after == before, name


def test_paths_inside_the_data_directory_resolve_in_the_workers_own():
    """A replica's upload paths reach a worker on another host as paths in that worker's data directory;
    a path outside the data directory travels as it is."""
    replica, worker = Path("/hosts/replica/data"), Path("/hosts/worker/data")
    upload = replica / "maps" / "m1" / "upload"
    ingest = IngestRequest("j1", "m1", upload / "cloud.pcd", Path("/elsewhere/t.tum"), {}, "sift")
    payload = json.loads(json.dumps(request_to_payload(ingest, replica)))
    assert payload["cloud_path"] == "data-dir:maps/m1/upload/cloud.pcd"
    back = request_from_payload(payload, worker)
    assert back.cloud_path == worker / "maps" / "m1" / "upload" / "cloud.pcd"
    assert back.trajectory_path == Path("/elsewhere/t.tum")


def test_libpq_url_of_an_sqlalchemy_url():
    assert libpq_conninfo("postgresql+psycopg://u:p@h:5433/db") == "postgresql://u:p@h:5433/db"


def test_a_finished_or_deleted_job_handed_over_again_is_not_run(tmp_path):
    engine = make_engine(f"sqlite:///{tmp_path / 's.sqlite3'}")
    upgrade_database(engine)
    repository = Repository(engine)
    worker = IngestWorker(repository, tmp_path / "data")
    _map_row, job = repository.create_map_with_job("street", "sift", {})
    repository.start_job(job.id)
    repository.fail_job(job.id, "done before")
    request = IngestRequest(
        job.id, job.map_id, tmp_path / "missing.pcd", tmp_path / "missing.tum", {}, "sift"
    )
    worker.run_now(request)  # a repeated delivery: nothing happens
    assert repository.get_job(job.id).message == "done before"
    worker.run_now(IngestRequest("nope", "nope", request.cloud_path, request.trajectory_path, {}, "sift"))
    assert repository.get_job(job.id).state == JobState.failed.value
    worker.shutdown()
    engine.dispose()
