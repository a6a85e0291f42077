"""Map jobs through procrastinate on PostgreSQL: API replicas defer them, ``lidar-reloc worker`` processes
claim and run them, and a job whose worker died (no heartbeat) is handed to another worker.

procrastinate keeps its queue in the service's own PostgreSQL database (no broker to run): a job is
claimed by one worker (``SELECT ... FOR UPDATE SKIP LOCKED``), workers heartbeat, and every worker sweeps for
jobs whose worker has stopped heartbeating and puts them back in the queue. The job's visible state
(``GET /v1/jobs/{id}``) stays in the service's jobs table, written by whichever worker runs it.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import sqlalchemy as sa
from sqlalchemy.engine import Engine, make_url

from app.config import AdaptationConfig
from app.io.types import PinholeCamera
from app.storage.jobs import AdaptationRequest, IngestRequest

log = logging.getLogger("lidar_reloc.queue")

QUEUE = "maps"
TASK = "lidar_reloc.map_job"
SCHEMA_LOCK_KEY = 0x4C52_0001  # pg_advisory_lock key: one process at a time applies the queue's schema
DATA_DIR_MARK = "data-dir:"  # a payload path relative to the running process's data directory


def is_postgresql(database_url: str) -> bool:
    return make_url(database_url).get_backend_name() == "postgresql"


def libpq_conninfo(database_url: str) -> str:
    """The libpq URL of an SQLAlchemy PostgreSQL URL (``postgresql+psycopg://`` -> ``postgresql://``)."""
    return make_url(database_url).set(drivername="postgresql").render_as_string(hide_password=False)


def make_queue_app(database_url: str) -> Any:
    """A procrastinate App on the service's PostgreSQL database (not opened)."""
    import procrastinate

    return procrastinate.App(connector=procrastinate.PsycopgConnector(conninfo=libpq_conninfo(database_url)))


def ensure_queue_schema(engine: Engine, queue_app: Any) -> None:
    """Create procrastinate's tables once (its own schema file), under an advisory lock (racing replicas)."""
    with engine.connect() as connection:
        connection.execute(sa.text("SELECT pg_advisory_lock(:key)"), {"key": SCHEMA_LOCK_KEY})
        try:
            present = connection.execute(sa.text("SELECT to_regclass('procrastinate_jobs')")).scalar()
            if present is None:
                # psycopg reads % as a placeholder even without parameters (procrastinate escapes them too)
                connection.exec_driver_sql(queue_app.schema_manager.get_schema().replace("%", "%%"))
                connection.commit()
                log.info("job queue schema created")
        finally:
            connection.execute(sa.text("SELECT pg_advisory_unlock(:key)"), {"key": SCHEMA_LOCK_KEY})
            connection.commit()


# ---- requests as JSON -------------------------------------------------------------------------------------
def _portable(path: Path, data_dir: Path | None) -> str:
    """A path relative to the data directory where it lies inside it: workers have data dirs of their own."""
    if data_dir is not None:
        try:
            return f"{DATA_DIR_MARK}{Path(path).relative_to(data_dir).as_posix()}"
        except ValueError:
            pass
    return str(path)


def _local(path: str, data_dir: Path | None) -> Path:
    if path.startswith(DATA_DIR_MARK):
        if data_dir is None:
            raise ValueError(f"{path}: a data-directory path, and no data directory given")
        return Path(data_dir) / path[len(DATA_DIR_MARK) :]
    return Path(path)


def request_to_payload(request: IngestRequest | AdaptationRequest, data_dir: Path | None = None) -> dict:
    """A JSON-able form of a job request (procrastinate stores task arguments as JSON); paths inside
    ``data_dir`` are written relative to it, so a worker reads them from its own data directory."""
    if isinstance(request, IngestRequest):
        return {
            "kind": "ingest",
            "job_id": request.job_id,
            "map_id": request.map_id,
            "cloud_path": _portable(request.cloud_path, data_dir),
            "trajectory_path": _portable(request.trajectory_path, data_dir),
            "params": request.params,
            "default_backend": request.default_backend,
        }
    return {
        "kind": "adapt",
        "job_id": request.job_id,
        "map_id": request.map_id,
        "work_dir": _portable(request.work_dir, data_dir),
        "image_paths": [_portable(p, data_dir) for p in request.image_paths],
        "poses": np.asarray(request.poses, np.float64).tolist(),
        "camera": dataclasses.asdict(request.camera),
        "config": dataclasses.asdict(request.config),
        "priors": None if request.priors is None else np.asarray(request.priors, np.float64).tolist(),
    }


def request_from_payload(payload: dict, data_dir: Path | None = None) -> IngestRequest | AdaptationRequest:
    from app.mapdb import config_from_dict

    if payload["kind"] == "ingest":
        return IngestRequest(
            payload["job_id"],
            payload["map_id"],
            _local(payload["cloud_path"], data_dir),
            _local(payload["trajectory_path"], data_dir),
            payload["params"],
            payload["default_backend"],
        )
    return AdaptationRequest(
        payload["job_id"],
        payload["map_id"],
        _local(payload["work_dir"], data_dir),
        tuple(_local(p, data_dir) for p in payload["image_paths"]),
        np.asarray(payload["poses"], np.float64),
        _camera_from_dict(payload["camera"]),
        config_from_dict(AdaptationConfig, payload["config"]),
        None if payload.get("priors") is None else np.asarray(payload["priors"], np.float64),
    )


def _camera_from_dict(values: dict[str, Any]) -> PinholeCamera:
    """JSON gave lists where the camera has tuples (its distortion)."""
    fixed: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}
    return PinholeCamera(**fixed)


class QueuedJobs:
    """The API side: defer a job whose row exists in state queued (IngestWorker.submit's counterpart)."""

    def __init__(self, database_url: str, data_dir: Path | None = None) -> None:
        self.app = make_queue_app(database_url)
        self.app.open()
        self.data_dir = data_dir

    def submit(self, request: IngestRequest | AdaptationRequest) -> None:
        payload = request_to_payload(request, self.data_dir)
        self.app.configure_task(name=TASK, queue=QUEUE).defer(payload=payload)

    def close(self) -> None:
        self.app.close()


# ---- the worker process -----------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class WorkerTiming:
    heartbeat_s: float = 2.0  # how often a worker says it is alive
    stalled_after_s: float = 30.0  # a worker silent this long is dead: its jobs go back in the queue
    poll_s: float = 1.0  # how often an idle worker looks for jobs (NOTIFY wakes it sooner)


async def requeue_stalled_jobs(queue_app: Any, stalled_after_s: float) -> int:
    """Put the jobs of workers silent for stalled_after_s back in the queue; how many."""
    stalled = await queue_app.job_manager.get_stalled_jobs(seconds_since_heartbeat=stalled_after_s)
    for job in stalled:
        log.warning("job %s: its worker stopped heartbeating; back in the queue", job.id)
        await queue_app.job_manager.retry_job(job)
    return len(stalled)


async def _sweep_forever(queue_app: Any, timing: WorkerTiming) -> None:
    while True:
        await asyncio.sleep(max(0.5, timing.stalled_after_s / 3.0))
        try:
            await requeue_stalled_jobs(queue_app, timing.stalled_after_s)
        except Exception:  # noqa: BLE001 - a database hiccup: sweep again next time
            log.exception("stalled-job sweep failed")


def run_worker(
    database_url: str,
    run_job: Callable[[IngestRequest | AdaptationRequest], None],
    timing: WorkerTiming,
    data_dir: Path | None = None,
) -> None:
    """Claim and run map jobs until SIGINT / SIGTERM (one at a time: a job uses the process's cores)."""
    queue_app = make_queue_app(database_url)

    @queue_app.task(name=TASK, queue=QUEUE)
    def map_job(payload: dict) -> None:  # runs in a thread: the heartbeat goes on meanwhile
        run_job(request_from_payload(payload, data_dir))

    async def main() -> None:
        async with queue_app.open_async():
            sweeper = asyncio.create_task(_sweep_forever(queue_app, timing))
            try:
                await queue_app.run_worker_async(
                    queues=[QUEUE],
                    concurrency=1,
                    update_heartbeat_interval=timing.heartbeat_s,
                    stalled_worker_timeout=timing.stalled_after_s,
                    fetch_job_polling_interval=timing.poll_s,
                    delete_jobs="successful",
                )
            finally:
                sweeper.cancel()

    asyncio.run(main())
