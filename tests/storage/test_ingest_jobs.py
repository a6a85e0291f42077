"""The ingest worker with real files: typed failures become failed jobs without leftovers; params JSON
turns into MapDatabaseConfig or a MapParamsError naming the key; progress never goes backwards."""

from __future__ import annotations

import time

import numpy as np
import pytest

from app.config import LocalizationConfig, MapDatabaseConfig
from app.io.trajectory import write_tum
from app.io.types import Trajectory
from app.storage.db import make_engine, upgrade_database
from app.storage.jobs import (
    IngestRequest,
    IngestWorker,
    MapParamsError,
    _Progress,
    localization_config_from_params,
    map_config_from_params,
)
from app.storage.repository import Repository


@pytest.fixture()
def worker(tmp_path, database_url):
    engine = make_engine(database_url)
    upgrade_database(engine)
    worker = IngestWorker(Repository(engine), tmp_path / "data")
    yield worker
    worker.shutdown()
    engine.dispose()


def _wait_finished(repository: Repository, job_id: str, timeout_s: float = 60.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        job = repository.get_job(job_id)
        if job.state in ("succeeded", "failed"):
            return job
        time.sleep(0.02)
    raise AssertionError(f"job {job_id} did not finish")


def _submit(worker: IngestWorker, cloud: np.ndarray, positions: np.ndarray, params: dict | None = None):
    map_row, job = worker.repository.create_map_with_job("m", "sift", params or {})
    upload = worker.upload_dir(map_row.id)
    upload.mkdir(parents=True)
    np.save(upload / "cloud.npy", cloud)
    poses = np.tile(np.eye(4), (len(positions), 1, 1))
    poses[:, :3, 3] = positions
    write_tum(upload / "trajectory.txt", Trajectory(poses))
    worker.submit(
        IngestRequest(
            job.id, map_row.id, upload / "cloud.npy", upload / "trajectory.txt", params or {}, "sift"
        )
    )
    return map_row, _wait_finished(worker.repository, job.id)


def test_unusable_cloud_fails_the_job_and_removes_the_upload(worker):
    cloud = np.zeros((100, 4), np.float32)
    cloud[7, 1] = np.nan
    map_row, job = _submit(worker, cloud, np.zeros((3, 3)))
    assert job.state == "failed" and job.message.startswith("invalid_point_cloud: cloud.npy:")
    assert "NaN" in job.message and str(worker.data_dir) not in job.message
    assert worker.repository.get_map(map_row.id).status == "failed"
    assert not worker.map_dir(map_row.id).exists()


def test_trajectory_outside_the_cloud_fails_the_job(worker):
    cloud = np.random.default_rng(0).uniform(0, 10, size=(1000, 4)).astype(np.float32)
    map_row, job = _submit(worker, cloud, np.array([[0.0, 0.0, 0.0], [500.0, 0.0, 0.0]]))
    assert job.state == "failed" and job.message.startswith("invalid_trajectory:")
    assert "outside the cloud's extent" in job.message
    assert not worker.map_dir(map_row.id).exists()


def test_stopped_worker_fails_queued_jobs_without_starting_them(worker):
    worker.shutdown()
    cloud = np.random.default_rng(0).uniform(0, 10, size=(1000, 4)).astype(np.float32)
    map_row, job = worker.repository.create_map_with_job("m", "sift", {})
    worker._run(
        IngestRequest(
            job.id,
            map_row.id,
            worker.upload_dir(map_row.id) / "c.npy",
            worker.upload_dir(map_row.id) / "t.txt",
            {},
            "sift",
        )
    )
    job = worker.repository.get_job(job.id)
    assert (job.state, job.started_at, job.message) == (
        "failed",
        None,
        "the service stopped before the job started",
    )
    assert cloud.shape == (1000, 4)


def test_params_become_map_database_config():
    config = map_config_from_params(
        {
            "interval_m": 2,
            "face_px": 320,
            "max_keypoints_per_face": 256,
            "projection": {"clahe": False},
            "retrieval": {"top_k_prime": 2},
        },
        "sift",
    )
    assert isinstance(config, MapDatabaseConfig)
    assert (config.projection.interval_m, config.projection.face_px, config.projection.clahe) == (
        2.0,
        320,
        False,
    )
    assert (config.backend, config.max_keypoints_per_face, config.retrieval.top_k_prime) == ("sift", 256, 2)
    assert map_config_from_params({}, "orb").backend == "orb"
    assert map_config_from_params({"backend": "sift"}, "xfeat").backend == "sift"


@pytest.mark.parametrize(
    ("params", "words"),
    [
        ({"intervl_m": 1}, "unknown key 'intervl_m'"),
        ({"projection": {"nope": 1}}, "params.projection: unknown setting(s) ['nope']"),
        ({"projection": [1]}, "params.projection: expected a JSON object"),
        ({"retrieval": {"top_k": "many"}}, "params.retrieval.top_k"),
        ({"radius_m": -1}, "params.radius_m: must be > 0"),
        ({"backend": "superpoint"}, "params.backend"),
    ],
)
def test_bad_params_name_the_key(params, words):
    with pytest.raises(MapParamsError) as error:
        map_config_from_params(params, "sift")
    assert words in str(error.value)


@pytest.mark.parametrize(
    ("localization", "words"),
    [
        ({"cluster_min_samples": 0}, "params.localization.cluster_min_samples: must be >= 1, got 0"),
        ({"max_keypoints": -1}, "params.localization.max_keypoints: must be >= 1"),
        ({"solver": "bogus"}, "params.localization.solver: 'bogus' is not one of"),
        (
            {"gate": "sketch"},
            "params.localization.gate: 'sketch' is not one of ['auto', 'thresholds']",
        ),
        ({"crop_max_side_px": 0}, "params.localization.crop_max_side_px: must be >= 32"),
        ({"ransac_confidence": 5}, "params.localization.ransac_confidence: must lie in [0, 1], got 5"),
        ({"min_match_score": float("nan")}, "params.localization.min_match_score: must be a finite number"),
        ({"prior_margin_m": float("-inf")}, "params.localization.prior_margin_m: must be a finite number"),
        ({"subpixel_band_rel": 2.0}, "params.localization.subpixel_band_rel: must lie in [0, 1]"),
        ({"tracking_views": 0}, "params.localization.tracking_views: must lie in [1, 20]"),
    ],
)
def test_bad_localization_settings_name_the_field(localization, words):
    for params in ({"localization": localization}, {"face_px": 320, "localization": localization}):
        with pytest.raises(MapParamsError) as error:
            map_config_from_params(params, "sift")
        assert words in str(error.value)
    with pytest.raises(MapParamsError):
        localization_config_from_params({"localization": localization})


def test_localization_settings_at_their_edges_are_accepted():
    edges = {
        "min_inliers": 0,
        "min_covisibility": 0,
        "min_cluster_matches": 0,
        "refine_iterations": 0,
        "rival_min_inliers": 0,
        "min_match_score": 1.0,
        "ransac_confidence": 0.0,
        "crop_max_side_px": 32,
        "max_view_distance_m": None,
        "prior_margin_m": None,
        "solver": "opencv_accurate",
        "gate": "thresholds",
    }
    config = localization_config_from_params({"localization": edges})
    assert (config.min_inliers, config.solver, config.gate) == (0, "opencv_accurate", "thresholds")
    assert localization_config_from_params({}) == LocalizationConfig()


def test_progress_is_monotonic_across_per_stage_fractions(worker):
    _map_row, job = worker.repository.create_map_with_job("m", "sift", {})
    worker.repository.start_job(job.id)
    progress = _Progress(worker.repository, job.id, worker._stop)
    seen = []
    for stage, fraction in [
        ("sampling", 0.0),
        ("panoramas", 0.5),
        ("panoramas", 1.0),
        ("retrieval_index", 0.0),
        ("some_new_stage", 0.0),
        ("writing", 0.0),
        ("done", 1.0),
        ("previews", 0.5),
    ]:
        progress(stage, fraction)
        seen.append(progress.value)
    assert seen == sorted(seen) and 0.0 < seen[-1] < 1.0
    assert worker.repository.get_job(job.id).stage == "previews"


def test_a_stored_preset_decides_the_maps_settings_under_its_overrides():
    params = {"preset": "full-matching", "face_px": 320, "localization": {"min_inliers": 30}}
    localization = localization_config_from_params(params)  # what the service's registry loads a map with
    assert localization.early_exit_inliers is None and localization.min_inliers == 30
    assert map_config_from_params(params, "sift").projection.face_px == 320
    assert localization_config_from_params({"localization": {"min_inliers": 30}}).early_exit_inliers == 150
    with pytest.raises(MapParamsError, match="params.preset: unknown preset 'quick'"):
        map_config_from_params({"preset": "quick"}, "sift")
