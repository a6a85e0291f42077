"""The running service: ``Service(settings)`` wires the parts (no disk); start()/stop() run them."""

from __future__ import annotations

import fcntl
import logging
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from datetime import timedelta
from pathlib import Path
from typing import IO

from app.api.auth import KeyStore
from app.api.limits import RelocalizationGate
from app.api.metrics import ServiceMetrics
from app.api.registry import MapRegistry
from app.api.streams import StreamCache
from app.api.uploads import remove_tree
from app.errors import MapDatabaseError
from app.features import FeatureBackend, get_backend
from app.settings import Settings
from app.storage.db import MapStatus, make_engine, schema_is_current, upgrade_database, utcnow
from app.storage.jobs import AdaptationRequest, AdaptFeatures, IngestRequest, IngestWorker
from app.storage.mapstore import open_map_store
from app.storage.queue import QueuedJobs, ensure_queue_schema, is_postgresql
from app.storage.repository import NotFound, Repository

log = logging.getLogger(__name__)


class DataDirLocked(RuntimeError):
    """Another service process uses this data directory."""


class NeedsPostgreSQL(RuntimeError):
    """--no-worker on a database that cannot hold the job queue."""


class Service:
    """Everything a request handler needs; started and stopped by the app's lifespan."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.keys = KeyStore.from_config(settings.api_keys, settings.api_keys_file)
        self.metrics = ServiceMetrics()
        self.backend_error: str | None = "not started"
        self.started = False
        self._lock_file: IO[str] | None = None
        self.queue: QueuedJobs | None = None  # --no-worker: map jobs go to the PostgreSQL job queue
        self.engine = make_engine(settings.resolved_database_url)  # connects on first use (start)
        self.repository = Repository(self.engine)
        # The shared data directory, or an S3 bucket (connects on first use: start)
        self.map_store = open_map_store(settings.map_store, settings.map_store_endpoint_url, ensure=False)
        self.registry = MapRegistry(
            self.repository,
            settings.data_dir,
            settings.max_loaded_maps,
            settings.threads,
            verify=settings.verify_map_checksums,
            store=self.map_store,
        )
        self.worker = IngestWorker(
            self.repository,
            settings.data_dir,
            settings.ingest_workers,
            on_ready=self._load_new_map,
            backend_for=self.new_map_backend,
            exclusive=self.registry.exclusive,
            store=self.map_store,
        )
        self.gate = RelocalizationGate(
            settings.max_concurrent_relocalizations,
            settings.max_queued_relocalizations,
            settings.queue_timeout_s,
            settings.retry_after_s,
        )
        self.streams = StreamCache(settings.max_streams, settings.max_stream_frames, settings.stream_ttl_s)
        self.executor = ThreadPoolExecutor(  # its threads start with the first relocalization
            settings.max_concurrent_relocalizations, thread_name_prefix="reloc"
        )
        self.metrics.watch(
            self.gate, lambda: len(self.registry), self.repository.job_counts, self.map_counts, self.readiness
        )
        self._maintenance_stop = threading.Event()
        self._maintenance_thread = threading.Thread(
            target=self._maintenance_loop, name="maintenance", daemon=True
        )

    @property
    def adapt_features(self) -> AdaptFeatures | None:
        """The adaptation trainer the worker runs (None: app.features.adapt.train.adapt_to_map)."""
        return self.worker.adapt_features

    @adapt_features.setter
    def adapt_features(self, trainer: AdaptFeatures | None) -> None:
        self.worker.adapt_features = trainer

    def start(self) -> None:
        """Lock the data dir, migrate, fail interrupted jobs, load the default backend, start maintenance."""
        settings = self.settings
        settings.data_dir.mkdir(parents=True, exist_ok=True)
        settings.maps_dir.mkdir(parents=True, exist_ok=True)
        if settings.no_worker:  # one of many replicas: the map store is shared, the workers own the jobs
            if not is_postgresql(settings.resolved_database_url):
                raise NeedsPostgreSQL(
                    "--no-worker needs LIDAR_RELOC_DATABASE_URL on PostgreSQL (the job queue)"
                )
        else:
            self._lock_data_dir(settings.data_dir)
        _set_threads(settings.threads)
        upgrade_database(self.engine)
        if not self.map_store.shared:
            self.map_store.ensure_bucket()
        if settings.no_worker:
            self.queue = QueuedJobs(settings.resolved_database_url, settings.data_dir)
            ensure_queue_schema(self.engine, self.queue.app)
        else:
            failed = self.worker.recover()
            if failed:
                log.warning("%d interrupted ingest job(s) marked failed at start-up", len(failed))
        self._load_default_backend()
        self._maintenance_thread.start()
        self.started = True
        if not self.keys.enabled:
            log.warning("no API keys configured: authentication is off (serve on 127.0.0.1 only)")

    @property
    def jobs_elsewhere(self) -> bool:
        """Jobs run by queue workers with data directories of their own (an S3 store, --no-worker)."""
        return self.queue is not None and not self.map_store.shared

    def submit_job(self, request: IngestRequest | AdaptationRequest) -> None:
        """Run a queued job: in this process's worker threads, or through the job queue (--no-worker)."""
        if self.queue is not None:
            self.queue.submit(request)
        else:
            self.worker.submit(request)

    def new_map_backend(self, name: str) -> FeatureBackend:
        """The backend new maps of ``name`` are built with (xfeat: the configured feature model)."""
        return get_backend(
            name, threads=self.settings.threads, model_dir=self.settings.new_map_model_dir(name)
        )

    def _load_default_backend(self) -> None:
        try:
            self.new_map_backend(self.settings.backend)
            self.backend_error = None
        except Exception as exc:  # noqa: BLE001 - reported by /readyz, the service still answers
            self.backend_error = f"{type(exc).__name__}: {exc}"
            log.error("feature backend %s unavailable: %s", self.settings.backend, self.backend_error)

    def _load_new_map(self, map_id: str) -> None:
        """Preload a newly ready map if the registry has room (never evicts for it)."""
        if len(self.registry) >= self.settings.max_loaded_maps:
            return
        try:
            self.registry.get(map_id)
        except Exception as exc:  # noqa: BLE001 - the map is still served, loaded on its first request
            log.warning("map %s could not be loaded after its ingest: %s", map_id, exc)

    def preload(self) -> None:
        for row in self.repository.list_maps(MapStatus.ready)[-self.settings.max_loaded_maps :]:
            try:
                self.registry.get(row.id)
            except Exception as exc:  # noqa: BLE001 - a broken map must not stop the others
                log.error("map %s could not be loaded: %s", row.id, exc)

    def purge_failed_maps(self) -> list[str]:
        """Delete failed maps older than failed_map_retention_s (rows, then files); their ids."""
        cutoff = utcnow() - timedelta(seconds=self.settings.failed_map_retention_s)
        purged = []
        for map_id in self.repository.failed_maps_finished_before(cutoff):
            self.registry.evict(map_id)
            try:
                self.repository.delete_map(map_id)
            except NotFound:  # deleted by an operator meanwhile
                continue
            remove_tree(self.worker.map_dir(map_id))
            self.worker.delete_stored(map_id)
            purged.append(map_id)
        if purged:
            log.info(
                "purged %d failed map(s) older than %g s: %s",
                len(purged),
                self.settings.failed_map_retention_s,
                ", ".join(purged),
            )
        return purged

    def remove_deleted_copies(self, min_age_s: float = 600.0) -> list[str]:
        """With an S3 store: remove this data directory's copies of maps deleted elsewhere; their ids.

        A directory without a map row is kept while anything in it changed within ``min_age_s`` (an
        upload in progress writes its files before the row exists)."""
        maps_dir = self.settings.maps_dir
        if self.map_store.shared or not maps_dir.is_dir():
            return []
        known = {row.id for row in self.repository.list_maps()}
        now, removed = time.time(), []
        for entry in maps_dir.iterdir():
            if entry.name in known or not entry.is_dir():
                continue
            newest = max((p.stat().st_mtime for p in entry.rglob("*")), default=entry.stat().st_mtime)
            if now - max(newest, entry.stat().st_mtime) >= min_age_s:
                self.registry.evict(entry.name)
                remove_tree(entry)
                removed.append(entry.name)
        if removed:
            log.info("removed the local copies of %d map(s) deleted elsewhere: %s", len(removed), removed)
        return removed

    def recheck_maps(self) -> dict[str, str]:
        """Verify changed loaded maps and damaged ones in full: mark them damaged or ready again.

        Returns {map_id: new status}."""
        changed = {}
        for map_id in self.registry.changed_on_disk():
            try:
                self.registry.verify_now(map_id)
            except MapDatabaseError as exc:
                self.registry.evict(map_id)
                self.repository.set_map_damaged(map_id, True, str(exc))
                changed[map_id] = MapStatus.damaged.value
                log.error("map %s is damaged on disk: %s", map_id, exc)
            else:
                self.registry.evict(map_id)  # the files changed but verify: reload them on the next request
        for row in self.repository.list_maps(MapStatus.damaged):
            try:
                self.registry.verify_now(row.id)
            except MapDatabaseError:
                continue
            self.repository.set_map_damaged(row.id, False)
            changed[row.id] = MapStatus.ready.value
            log.warning("map %s verifies again: ready", row.id)
        return changed

    def _maintenance_loop(self) -> None:
        """Purge failed maps and recheck map files periodically until stop()."""
        tasks = [
            (self.purge_failed_maps, min(600.0, max(1.0, self.settings.failed_map_retention_s / 4))),
            (self.recheck_maps, self.settings.map_recheck_interval_s),
        ]
        if not self.map_store.shared:
            tasks.append((self.remove_deleted_copies, self.settings.map_recheck_interval_s))
        due = [0.0] * len(tasks)
        while True:
            now = time.monotonic()
            for k, (task, interval) in enumerate(tasks):
                if now >= due[k]:
                    due[k] = now + interval
                    try:
                        task()
                    except Exception as exc:  # noqa: BLE001 - a busy database must not end the thread
                        log.warning("%s: %s", task.__name__, exc)
            if self._maintenance_stop.wait(max(0.05, min(due) - time.monotonic())):
                return

    def map_counts(self) -> dict[str, int]:
        counts = {status.value: 0 for status in MapStatus}
        for row in self.repository.list_maps():
            counts[row.status] = counts.get(row.status, 0) + 1
        return counts

    def readiness(self) -> dict[str, str]:
        checks: dict[str, str] = {}
        try:
            self.repository.ping()
            checks["database"] = (
                "ok" if schema_is_current(self.engine) else "schema is not at the newest revision"
            )
        except Exception as exc:  # noqa: BLE001
            checks["database"] = f"unreachable: {type(exc).__name__}: {exc}"
        checks["feature_backend"] = "ok" if self.backend_error is None else self.backend_error
        return checks

    def stop(self) -> None:
        """Stop maintenance, the ingest worker, the relocalization threads, the database and the lock."""
        if not self.started:
            return
        self._maintenance_stop.set()
        self._maintenance_thread.join(timeout=10)
        self.worker.shutdown()
        if self.queue is not None:
            self.queue.close()
            self.queue = None
        self.executor.shutdown(wait=True, cancel_futures=True)
        self.engine.dispose()
        self.started = False
        if self._lock_file is not None:
            self._lock_file.close()
            self._lock_file = None

    def _lock_data_dir(self, data_dir: Path) -> None:
        """An exclusive flock for the process's life (the kernel releases it even on SIGKILL)."""
        handle = open(data_dir / ".lock", "a+")  # noqa: SIM115 - held open until stop()
        try:
            fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.close()
            raise DataDirLocked(
                f"{data_dir}: another lidar-reloc service is using this data directory"
            ) from None
        handle.seek(0)
        handle.truncate()
        handle.write(str(os.getpid()))
        handle.flush()
        self._lock_file = handle


def _set_threads(threads: int) -> None:
    """Size OpenCV's thread pool (FAISS runs on one thread wherever it is called: one_faiss_thread)."""
    import cv2

    cv2.setNumThreads(threads)
