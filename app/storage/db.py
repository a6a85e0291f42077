"""SQLAlchemy schema of the service database and the engine; the schema changes only through Alembic."""

from __future__ import annotations

from datetime import UTC, datetime
from enum import Enum
from pathlib import Path

from sqlalchemy import (
    JSON,
    BigInteger,
    DateTime,
    Float,
    ForeignKey,
    Integer,
    String,
    Text,
    create_engine,
    event,
)
from sqlalchemy.engine import Engine
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

SQLITE_BUSY_TIMEOUT_MS = 10_000


class MapStatus(str, Enum):
    ingesting = "ingesting"
    ready = "ready"
    failed = "failed"
    damaged = "damaged"  # ready once; a file changed on disk since (MapRegistry.verify_now); not served


class JobState(str, Enum):
    queued = "queued"
    running = "running"
    succeeded = "succeeded"
    failed = "failed"


def utcnow() -> datetime:
    return datetime.now(UTC)


class Base(DeclarativeBase):
    pass


class MapRow(Base):
    __tablename__ = "maps"

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    name: Mapped[str] = mapped_column(String(200), nullable=False)
    status: Mapped[str] = mapped_column(String(16), nullable=False, index=True)
    backend: Mapped[str] = mapped_column(String(16), nullable=False)
    params: Mapped[dict] = mapped_column(JSON, nullable=False, default=dict)
    n_points: Mapped[int | None] = mapped_column(BigInteger)
    n_panoramas: Mapped[int | None] = mapped_column(Integer)
    extent: Mapped[dict | None] = mapped_column(JSON)
    # Set by an adaptation job: {"path", "manifest_sha256", "trained_at", "views", "pairs", "iterations", ...}
    # of the model the map's features were re-extracted with (None: the bundled model).
    feature_model: Mapped[dict | None] = mapped_column(JSON)
    directory: Mapped[str] = mapped_column(String(300), nullable=False)  # relative to the data dir
    message: Mapped[str | None] = mapped_column(Text)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), nullable=False, default=utcnow)
    ready_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))

    jobs: Mapped[list[JobRow]] = relationship(back_populates="map", cascade="all, delete-orphan")
    panoramas: Mapped[list[PanoramaRow]] = relationship(
        back_populates="map", cascade="all, delete-orphan", order_by="PanoramaRow.index"
    )
    files: Mapped[list[MapFileRow]] = relationship(back_populates="map", cascade="all, delete-orphan")


class JobRow(Base):
    __tablename__ = "jobs"

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    map_id: Mapped[str] = mapped_column(ForeignKey("maps.id", ondelete="CASCADE"), nullable=False, index=True)
    kind: Mapped[str] = mapped_column(String(16), nullable=False, default="ingest")
    state: Mapped[str] = mapped_column(String(16), nullable=False, index=True)
    stage: Mapped[str | None] = mapped_column(String(64))
    progress: Mapped[float] = mapped_column(Float, nullable=False, default=0.0)
    message: Mapped[str | None] = mapped_column(Text)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), nullable=False, default=utcnow)
    started_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    finished_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))

    map: Mapped[MapRow] = relationship(back_populates="jobs")


class PanoramaRow(Base):
    __tablename__ = "panoramas"

    map_id: Mapped[str] = mapped_column(ForeignKey("maps.id", ondelete="CASCADE"), primary_key=True)
    index: Mapped[int] = mapped_column(Integer, primary_key=True)
    # T_map_pano as position + quaternion (x, y, z, w).
    x: Mapped[float] = mapped_column(Float, nullable=False)
    y: Mapped[float] = mapped_column(Float, nullable=False)
    z: Mapped[float] = mapped_column(Float, nullable=False)
    qx: Mapped[float] = mapped_column(Float, nullable=False)
    qy: Mapped[float] = mapped_column(Float, nullable=False)
    qz: Mapped[float] = mapped_column(Float, nullable=False)
    qw: Mapped[float] = mapped_column(Float, nullable=False)
    image_path: Mapped[str] = mapped_column(String(300), nullable=False)  # relative to the map directory

    map: Mapped[MapRow] = relationship(back_populates="panoramas")


class MapFileRow(Base):
    __tablename__ = "map_files"

    map_id: Mapped[str] = mapped_column(ForeignKey("maps.id", ondelete="CASCADE"), primary_key=True)
    path: Mapped[str] = mapped_column(String(300), primary_key=True)  # relative to the map's directory
    size_bytes: Mapped[int] = mapped_column(BigInteger, nullable=False)
    sha256: Mapped[str] = mapped_column(String(64), nullable=False)

    map: Mapped[MapRow] = relationship(back_populates="files")


def _configure_sqlite(dbapi_connection, _record) -> None:
    """WAL (readers run while the worker writes), a busy timeout and foreign keys."""
    cursor = dbapi_connection.cursor()
    cursor.execute("PRAGMA journal_mode=WAL")
    cursor.execute(f"PRAGMA busy_timeout={SQLITE_BUSY_TIMEOUT_MS}")
    cursor.execute("PRAGMA foreign_keys=ON")
    cursor.execute("PRAGMA synchronous=NORMAL")
    cursor.close()


def make_engine(url: str) -> Engine:
    """Engine for any SQLAlchemy URL; SQLite gets WAL, busy timeout, foreign keys, cross-thread use."""
    if url.startswith("sqlite"):
        engine = create_engine(
            url, connect_args={"check_same_thread": False, "timeout": SQLITE_BUSY_TIMEOUT_MS / 1000}
        )
        event.listen(engine, "connect", _configure_sqlite)
        return engine
    return create_engine(url, pool_pre_ping=True)


MIGRATIONS_DIR = Path(__file__).resolve().parents[2] / "migrations"


def _alembic_config(url: str):
    from alembic.config import Config

    if not (MIGRATIONS_DIR / "env.py").is_file():
        raise RuntimeError(
            f"{MIGRATIONS_DIR}: Alembic migrations directory missing (install from the repository)"
        )
    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS_DIR))
    config.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return config


def upgrade_database(engine: Engine, revision: str = "head") -> None:
    """Create or upgrade the schema to ``revision`` with Alembic."""
    from alembic import command

    config = _alembic_config(engine.url.render_as_string(hide_password=False))
    with engine.begin() as connection:
        config.attributes["connection"] = connection
        command.upgrade(config, revision)


def schema_is_current(engine: Engine) -> bool:
    """Whether the database is at the newest Alembic revision (what /readyz checks)."""
    from alembic.runtime.migration import MigrationContext
    from alembic.script import ScriptDirectory

    script = ScriptDirectory.from_config(_alembic_config(engine.url.render_as_string(hide_password=False)))
    with engine.connect() as connection:
        current = MigrationContext.configure(connection).get_current_heads()
    return set(current) == set(script.get_heads())
