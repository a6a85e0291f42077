"""Service database access; each method is one transaction returning detached rows (no relationships loaded).

Jobs: queued -> running -> succeeded | failed (or queued -> failed), at most one unfinished per map."""

from __future__ import annotations

import uuid
from collections.abc import Iterable
from dataclasses import dataclass
from datetime import UTC, datetime

from sqlalchemy import delete, func, select
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session, sessionmaker

from app.storage.db import JobRow, JobState, MapFileRow, MapRow, MapStatus, PanoramaRow, utcnow

JOB_TRANSITIONS: dict[JobState, frozenset[JobState]] = {
    JobState.queued: frozenset({JobState.running, JobState.failed}),
    # running -> queued: its worker died and the job queue hands it to another (app.storage.queue)
    JobState.running: frozenset({JobState.succeeded, JobState.failed, JobState.queued}),
    JobState.succeeded: frozenset(),
    JobState.failed: frozenset(),
}


class InvalidTransition(RuntimeError):
    """A job was asked to move to a state its current state does not lead to."""


class NotFound(LookupError):
    """No row with that id."""


class MapBusy(RuntimeError):
    """The map is not ready, or another of its jobs is still queued or running."""


@dataclass(frozen=True)
class PanoramaRecord:
    """A panorama's position, quaternion (x, y, z, w) and preview image path."""

    index: int
    position: tuple[float, float, float]
    quaternion_xyzw: tuple[float, float, float, float]
    image_path: str


@dataclass(frozen=True)
class FileRecord:
    path: str
    size_bytes: int
    sha256: str


@dataclass(frozen=True)
class IngestSummary:
    n_points: int
    n_panoramas: int
    extent: dict


def new_id() -> str:
    return uuid.uuid4().hex


def _queued_job(map_id: str, kind: str) -> JobRow:
    return JobRow(
        id=new_id(), map_id=map_id, kind=kind, state=JobState.queued.value, progress=0.0, created_at=utcnow()
    )


def _transition(job: JobRow, new_state: JobState) -> None:
    current = JobState(job.state)
    if new_state not in JOB_TRANSITIONS[current]:
        raise InvalidTransition(f"job {job.id}: cannot go from {current.value} to {new_state.value}")
    job.state = new_state.value


class Repository:
    def __init__(self, engine: Engine) -> None:
        self.engine = engine
        self._sessions = sessionmaker(engine, expire_on_commit=False)

    # --- maps -------------------------------------------------------------------------------------------
    def create_map_with_job(
        self, name: str, backend: str, params: dict, map_id: str | None = None
    ) -> tuple[MapRow, JobRow]:
        """A new map in status ingesting and its queued ingest job, in one transaction."""
        map_id = map_id or new_id()
        with self._sessions.begin() as session:
            map_row = MapRow(
                id=map_id,
                name=name,
                status=MapStatus.ingesting.value,
                backend=backend,
                params=params,
                directory=f"maps/{map_id}",
                created_at=utcnow(),
            )
            job = _queued_job(map_id, "ingest")
            session.add_all([map_row, job])
        return map_row, job

    def set_map_params(self, map_id: str, params: dict) -> MapRow:
        """Replace a map's params (NotFound without it)."""
        with self._sessions.begin() as session:
            row = session.get(MapRow, map_id)
            if row is None:
                raise NotFound(f"map {map_id}")
            row.params = dict(params)
        return row

    def get_map(self, map_id: str) -> MapRow | None:
        with self._sessions() as session:
            return session.get(MapRow, map_id)

    def list_maps(self, status: MapStatus | None = None) -> list[MapRow]:
        query = select(MapRow).order_by(MapRow.created_at, MapRow.id)
        if status is not None:
            query = query.where(MapRow.status == status.value)
        with self._sessions() as session:
            return list(session.scalars(query))

    def panoramas(self, map_id: str) -> list[PanoramaRow]:
        query = select(PanoramaRow).where(PanoramaRow.map_id == map_id).order_by(PanoramaRow.index)
        with self._sessions() as session:
            return list(session.scalars(query))

    def panorama(self, map_id: str, index: int) -> PanoramaRow | None:
        with self._sessions() as session:
            return session.get(PanoramaRow, (map_id, index))

    def map_files(self, map_id: str) -> list[MapFileRow]:
        query = select(MapFileRow).where(MapFileRow.map_id == map_id).order_by(MapFileRow.path)
        with self._sessions() as session:
            return list(session.scalars(query))

    def set_map_damaged(self, map_id: str, damaged: bool, message: str | None = None) -> None:
        """ready -> damaged (with the reason) or damaged -> ready; any other status is left alone."""
        source, target = (
            (MapStatus.ready, MapStatus.damaged) if damaged else (MapStatus.damaged, MapStatus.ready)
        )
        with self._sessions.begin() as session:
            row = session.get(MapRow, map_id)
            if row is not None and row.status == source.value:
                row.status, row.message = target.value, message

    def failed_maps_finished_before(self, cutoff: datetime) -> list[str]:
        """Ids of failed maps whose last job finished before ``cutoff`` (aware; SQLite returns naive UTC)."""
        ids = []
        for row in self.list_maps(MapStatus.failed):
            job = self.latest_job_for_map(row.id)
            finished = None if job is None else job.finished_at
            if finished is None:
                continue
            if finished.tzinfo is None:
                finished = finished.replace(tzinfo=UTC)
            if finished < cutoff:
                ids.append(row.id)
        return ids

    def delete_map(self, map_id: str) -> None:
        """Remove a map and, by cascade, its jobs, panoramas and file rows."""
        with self._sessions.begin() as session:
            row = session.get(MapRow, map_id)
            if row is None:
                raise NotFound(f"map {map_id}")
            for table in (PanoramaRow, MapFileRow, JobRow):
                session.execute(delete(table).where(table.map_id == map_id))
            session.delete(row)

    # --- jobs -------------------------------------------------------------------------------------------
    def get_job(self, job_id: str) -> JobRow | None:
        with self._sessions() as session:
            return session.get(JobRow, job_id)

    def latest_job_for_map(self, map_id: str) -> JobRow | None:
        query = select(JobRow).where(JobRow.map_id == map_id).order_by(JobRow.created_at.desc()).limit(1)
        with self._sessions() as session:
            return session.scalars(query).first()

    def start_job(self, job_id: str) -> JobRow:
        """queued -> running."""
        with self._sessions.begin() as session:
            job = self._job(session, job_id)
            _transition(job, JobState.running)
            job.started_at = utcnow()
            job.stage = "starting"
        return job

    def requeue_job(self, job_id: str, reason: str) -> JobRow:
        """running -> queued, progress reset: the job runs again from the start on another worker."""
        with self._sessions.begin() as session:
            job = self._job(session, job_id)
            _transition(job, JobState.queued)
            job.stage, job.progress, job.started_at, job.message = "requeued", 0.0, None, reason
        return job

    def update_progress(self, job_id: str, stage: str, progress: float) -> None:
        """Stage name and fraction 0..1 of a running job (ignored once the job has finished)."""
        with self._sessions.begin() as session:
            job = self._job(session, job_id)
            if job.state == JobState.running.value:
                job.stage = stage
                job.progress = float(min(max(progress, 0.0), 1.0))

    def complete_ingest(
        self,
        job_id: str,
        summary: IngestSummary,
        panoramas: Iterable[PanoramaRecord],
        files: Iterable[FileRecord],
        feature_model: dict | None = None,
    ) -> None:
        """running -> succeeded, map -> ready with its panoramas, files and feature_model: one transaction."""
        with self._sessions.begin() as session:
            job = self._job(session, job_id)
            map_row = self._map(session, job.map_id)
            _transition(job, JobState.succeeded)
            job.progress, job.stage, job.finished_at, job.message = 1.0, "done", utcnow(), None
            session.add_all(
                PanoramaRow(
                    map_id=map_row.id,
                    index=p.index,
                    x=p.position[0],
                    y=p.position[1],
                    z=p.position[2],
                    qx=p.quaternion_xyzw[0],
                    qy=p.quaternion_xyzw[1],
                    qz=p.quaternion_xyzw[2],
                    qw=p.quaternion_xyzw[3],
                    image_path=p.image_path,
                )
                for p in panoramas
            )
            session.add_all(
                MapFileRow(map_id=map_row.id, path=f.path, size_bytes=f.size_bytes, sha256=f.sha256)
                for f in files
            )
            map_row.status = MapStatus.ready.value
            map_row.n_points, map_row.n_panoramas = summary.n_points, summary.n_panoramas
            map_row.extent, map_row.ready_at, map_row.message = summary.extent, utcnow(), None
            map_row.feature_model = feature_model

    def create_adaptation_job(self, map_id: str) -> JobRow:
        """A queued adaptation job of a ready, idle map (else MapBusy / NotFound), in one transaction."""
        with self._sessions.begin() as session:
            map_row = session.get(MapRow, map_id)
            if map_row is None:
                raise NotFound(f"map {map_id}")
            if map_row.status != MapStatus.ready.value:
                raise MapBusy(f"map {map_id}: status is {map_row.status}")
            running = session.scalars(
                select(JobRow).where(
                    JobRow.map_id == map_id,
                    JobRow.state.in_([JobState.queued.value, JobState.running.value]),
                )
            ).first()
            if running is not None:
                raise MapBusy(f"map {map_id}: its {running.kind} job {running.id} is still {running.state}")
            job = _queued_job(map_id, "adapt")
            session.add(job)
        return job

    def unfinished_job_for_map(self, map_id: str) -> JobRow | None:
        query = select(JobRow).where(
            JobRow.map_id == map_id, JobRow.state.in_([JobState.queued.value, JobState.running.value])
        )
        with self._sessions() as session:
            return session.scalars(query).first()

    def complete_adaptation(self, job_id: str, files: Iterable[FileRecord], feature_model: dict) -> None:
        """running -> succeeded, the map's files and feature_model replaced, in one transaction."""
        with self._sessions.begin() as session:
            job = self._job(session, job_id)
            _transition(job, JobState.succeeded)
            job.progress, job.stage, job.finished_at, job.message = 1.0, "done", utcnow(), None
            self._replace_files(session, job.map_id, files)
            self._map(session, job.map_id).feature_model = feature_model

    def replace_map_files(self, map_id: str, files: Iterable[FileRecord], feature_model: dict | None) -> None:
        """Re-record a map's files and feature model from its database on disk (crash recovery)."""
        with self._sessions.begin() as session:
            self._replace_files(session, map_id, files)
            self._map(session, map_id).feature_model = feature_model

    @staticmethod
    def _replace_files(session: Session, map_id: str, files: Iterable[FileRecord]) -> None:
        session.execute(delete(MapFileRow).where(MapFileRow.map_id == map_id))
        session.add_all(
            MapFileRow(map_id=map_id, path=f.path, size_bytes=f.size_bytes, sha256=f.sha256) for f in files
        )

    def fail_job(self, job_id: str, message: str) -> None:
        """queued|running -> failed; its map becomes failed with the same message."""
        with self._sessions.begin() as session:
            job = self._job(session, job_id)
            _transition(job, JobState.failed)
            job.message, job.finished_at = message, utcnow()
            map_row = session.get(MapRow, job.map_id)
            if map_row is not None and map_row.status == MapStatus.ingesting.value:
                map_row.status, map_row.message = MapStatus.failed.value, message

    def unfinished_jobs(self) -> list[JobRow]:
        """Jobs queued or running (at start-up: a dead process's)."""
        query = (
            select(JobRow)
            .where(JobRow.state.in_([JobState.queued.value, JobState.running.value]))
            .order_by(JobRow.created_at)
        )
        with self._sessions() as session:
            return list(session.scalars(query))

    def job_counts(self) -> dict[str, int]:
        query = select(JobRow.state, func.count()).group_by(JobRow.state)
        with self._sessions() as session:
            counts = {state.value: 0 for state in JobState}
            counts.update({state: int(n) for state, n in session.execute(query)})
            return counts

    def ping(self) -> None:
        """Raise when the database cannot be reached."""
        with self._sessions() as session:
            session.execute(select(1))

    @staticmethod
    def _job(session: Session, job_id: str) -> JobRow:
        job = session.get(JobRow, job_id)
        if job is None:
            raise NotFound(f"job {job_id}")
        return job

    @staticmethod
    def _map(session: Session, map_id: str) -> MapRow:
        row = session.get(MapRow, map_id)
        if row is None:
            raise NotFound(f"map {map_id}")
        return row
