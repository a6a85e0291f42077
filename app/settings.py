"""The service's runtime settings (paths, keys, limits); the method's tunables live in ``app.config``."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from app.features import resolve_model_dir

DATABASE_FILE = "lidar_reloc.sqlite3"


class Settings(BaseSettings):
    """Service configuration. ``LIDAR_RELOC_<FIELD>`` in the environment overrides each default."""

    model_config = SettingsConfigDict(env_prefix="LIDAR_RELOC_", extra="ignore", frozen=True)

    data_dir: Path = Field(Path("data"), description="Maps, uploads and the default SQLite database.")
    database_url: str | None = Field(
        None, description="Any SQLAlchemy URL; default sqlite:///<data_dir>/lidar_reloc.sqlite3."
    )
    api_keys: str = Field(
        "",
        description='Comma-separated role:key pairs, e.g. "operator:k1,robot:k2" (roles: operator, robot).',
    )
    api_keys_file: Path | None = Field(
        None, description="File with one role:key (or role:sha256:<hex>) per line; # starts a comment."
    )
    backend: str = Field("xfeat", description="Feature backend for new maps: xfeat, aliked, sift or orb.")
    feature_model: str = Field(
        "general",
        description="XFeat model of new maps: general (trained on generated towns), bundled (the "
        "package's XFeat) or a model folder; a map keeps the model it was built with.",
    )
    threads: int = Field(
        default_factory=lambda: os.cpu_count() or 1, ge=1, description="OpenCV / onnxruntime threads."
    )
    max_concurrent_relocalizations: int = Field(
        default_factory=lambda: os.cpu_count() or 1, ge=1, description="Relocalizations running at once."
    )
    max_queued_relocalizations: int = Field(
        8, ge=0, description="Requests allowed to wait for a free slot; beyond that: 503 + Retry-After."
    )
    queue_timeout_s: float = Field(30.0, gt=0, description="Longest wait for a slot before answering 503.")
    retry_after_s: int = Field(2, ge=1, description="Retry-After header value of 503 answers (seconds).")
    ingest_workers: int = Field(1, ge=1, description="Map ingest jobs running at once (background threads).")
    no_worker: bool = Field(
        False,
        description="API only (serve --no-worker): map jobs go to the PostgreSQL job queue that "
        "`lidar-reloc worker` processes run; no data-directory lock, so replicas share the map store.",
    )
    map_store: str = Field(
        "",
        description="Where map files live between processes: empty (the data directory, shared by "
        "every process) or s3://bucket[/prefix] (an S3-compatible store; each process's data directory "
        "is then its own cache). Credentials: the AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY variables.",
    )
    map_store_endpoint_url: str | None = Field(
        None, description="The S3 endpoint of map_store (e.g. http://swift:8080); default AWS's."
    )
    worker_heartbeat_s: float = Field(2.0, gt=0, description="How often a queue worker says it is alive.")
    worker_stalled_after_s: float = Field(
        30.0, gt=0, description="A queue worker silent this long is dead: its job goes to another worker."
    )
    max_loaded_maps: int = Field(4, ge=1, description="Maps kept in memory (least recently used evicted).")
    verify_map_checksums: bool = Field(
        True, description="Check every map file's SHA-256 when a map is loaded into memory."
    )
    max_streams: int = Field(
        256, ge=1, description="Robot streams whose recent frames are kept for multi-frame queries (LRU)."
    )
    max_stream_frames: int = Field(
        8, ge=2, le=32, description="Frames one multi-frame query may join (this one and earlier ones)."
    )
    stream_ttl_s: float = Field(
        120.0, gt=0, description="How long a streamed frame's matches stay usable by later queries."
    )
    max_image_bytes: int = Field(20_000_000, gt=0, description="Largest query image upload (bytes).")
    max_image_pixels: int = Field(40_000_000, gt=0, description="Largest query image (pixels, from header).")
    max_cloud_bytes: int = Field(2_000_000_000, gt=0, description="Largest point cloud upload (bytes).")
    max_trajectory_bytes: int = Field(50_000_000, gt=0, description="Largest trajectory upload (bytes).")
    max_adaptation_images: int = Field(
        1000,
        ge=1,
        le=1000,
        description="Most camera images one adaptation upload may hold "
        "(the multipart parser takes 1000 files).",
    )
    max_adaptation_bytes: int = Field(
        4_000_000_000, gt=0, description="Largest adaptation upload, all images and poses together (bytes)."
    )
    failed_map_retention_s: float = Field(
        7 * 86400.0,
        ge=0,
        description="Failed maps (their rows and job) are deleted this long after their ingest "
        "failed (GET /v1/jobs/{id} says why until then).",
    )
    map_recheck_interval_s: float = Field(
        30.0,
        gt=0,
        description="How often the loaded maps' files are compared with their state at load (size, "
        "time, inode); a changed one is verified in full and marked damaged when it fails.",
    )
    max_concurrent_uploads: int = Field(
        4, ge=1, description="Map and adaptation uploads read at once; one more is answered 503 at once."
    )
    header_timeout_s: float = Field(
        10.0,
        gt=0,
        description="A request's line and headers must arrive within this (else the connection "
        "is closed: slow or stalled clients).",
    )
    body_idle_timeout_s: float = Field(
        30.0, gt=0, description="Longest pause while a request body is sent (else the connection is closed)."
    )

    @field_validator("backend")
    @classmethod
    def _known_backend(cls, value: str) -> str:
        if value not in ("xfeat", "aliked", "sift", "orb"):
            raise ValueError(f"unknown feature backend {value!r} (xfeat, aliked, sift, orb)")
        return value

    @field_validator("map_store")
    @classmethod
    def _known_store(cls, value: str) -> str:
        if value:
            from app.storage.mapstore import S3Location

            S3Location.parse(value)
        return value

    @field_validator("feature_model")
    @classmethod
    def _known_model(cls, value: str) -> str:
        folder = resolve_model_dir(value)
        if folder is not None and not (folder / "manifest.json").is_file():
            raise ValueError(f"feature model {value!r}: no model folder with a manifest.json there")
        return value

    def new_map_model_dir(self, backend: str) -> Path | None:
        """The model folder new maps of ``backend`` are built with (None: the bundled files)."""
        return resolve_model_dir(self.feature_model) if backend == "xfeat" else None

    @property
    def resolved_database_url(self) -> str:
        """The database URL (default: an SQLite file in the data directory)."""
        if self.database_url:
            return self.database_url
        return f"sqlite:///{(self.data_dir / DATABASE_FILE).resolve()}"

    @property
    def maps_dir(self) -> Path:
        return self.data_dir / "maps"


def load_settings(**overrides: Any) -> Settings:
    return Settings(**{k: v for k, v in overrides.items() if v is not None})
