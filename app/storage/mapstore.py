"""Where map files live between processes: the shared data directory, or an S3-compatible object store.

Every process keeps a working copy under its own ``<data_dir>/maps/<map_id>/``. With the shared directory
(the default) that copy *is* the store and every method here is a no-op. With ``s3://bucket/prefix`` the
copy is a cache: uploads and adaptation images are put in the store before their job is queued, a worker
fetches them, and a published database is put as content-addressed blobs (``blobs/<sha256>``) before its
rows say the map is ready; a replica fetches the files its map's rows list, checks each SHA-256, and swaps
them in as one directory rename. Why blobs by checksum: an adaptation publishes a new database under new
keys, so a replica still serving the old one never reads a half-replaced file.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import uuid
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol
from urllib.parse import urlparse

from app.errors import MapDatabaseError
from app.mapdb import publish_directory

log = logging.getLogger(__name__)

FETCHED_MARKER = ".fetched.json"  # beside db/: {path: sha256} of the files fetched into it
CHUNK_BYTES = 8 * 2**20
TRANSFER_THREADS = 4  # files put or fetched at once


class FileEntry(Protocol):
    """One published file as the map's rows list it (repository.FileRecord, db.MapFileRow)."""

    @property
    def path(self) -> str: ...  # relative to the map's directory, e.g. db/manifest.json

    @property
    def size_bytes(self) -> int: ...

    @property
    def sha256(self) -> str: ...


class MapStoreError(MapDatabaseError):
    """The object store cannot be reached, or holds something other than what the map's rows say."""

    code = "map_store_unavailable"


class MapStore(Protocol):
    """Puts and gets a map's files by their path under the map's directory."""

    shared: bool  # True: every process sees the same data directory; nothing to put or get

    def put_file(self, map_id: str, relpath: str, local: Path) -> None: ...

    def get_file(self, map_id: str, relpath: str, local: Path) -> bool: ...

    def put_blob(self, map_id: str, record: FileEntry, local: Path) -> None: ...

    def get_blob(self, map_id: str, record: FileEntry, local: Path) -> None: ...

    def delete(self, map_id: str, under: str = "") -> int: ...

    def ensure_bucket(self) -> None: ...


class SharedDirectoryStore:
    """The data directory is shared storage (one host, or NFS-like): every file is already in place."""

    shared = True

    def put_file(self, map_id: str, relpath: str, local: Path) -> None:  # noqa: ARG002  the store interface
        return None

    def get_file(self, map_id: str, relpath: str, local: Path) -> bool:  # noqa: ARG002  the store interface
        return local.is_file()

    def put_blob(self, map_id: str, record: FileEntry, local: Path) -> None:  # noqa: ARG002  the store interface
        return None

    def get_blob(self, map_id: str, record: FileEntry, local: Path) -> None:  # noqa: ARG002  the store interface
        raise MapStoreError(f"file missing: {record.path}", source=f"map {map_id}")

    def delete(self, map_id: str, under: str = "") -> int:  # noqa: ARG002  the store interface
        return 0

    def ensure_bucket(self) -> None:
        return None


@dataclass(frozen=True)
class S3Location:
    bucket: str
    prefix: str  # "" or ending in "/"

    @classmethod
    def parse(cls, url: str) -> S3Location:
        parsed = urlparse(url)
        if parsed.scheme != "s3" or not parsed.netloc:
            raise ValueError(f"map store {url!r}: expected s3://bucket[/prefix]")
        prefix = parsed.path.strip("/")
        return cls(parsed.netloc, f"{prefix}/" if prefix else "")


class S3MapStore:
    """Map files in an S3-compatible bucket (boto3; credentials from the usual AWS_* variables)."""

    shared = False

    def __init__(self, url: str, endpoint_url: str | None = None, client: Any = None) -> None:
        self.location = S3Location.parse(url)
        if client is None:
            import boto3
            from botocore.config import Config

            client = boto3.client(
                "s3",
                endpoint_url=endpoint_url or None,
                config=Config(s3={"addressing_style": "path"}, retries={"max_attempts": 3}),
            )
            # Stores that predate S3's CRC checksums (Swift's s3api, older MinIO and Ceph) require it.
            client.meta.events.register("before-sign.s3.DeleteObjects", _add_content_md5)
        self._s3 = client

    def _key(self, map_id: str, tail: str) -> str:
        return f"{self.location.prefix}maps/{map_id}/{tail}"

    def ensure_bucket(self) -> None:
        """Create the bucket if it is missing (a replica and a worker may race: both succeed)."""
        from botocore.exceptions import ClientError

        try:
            self._s3.head_bucket(Bucket=self.location.bucket)
            return
        except ClientError as exc:
            if exc.response.get("Error", {}).get("Code") not in ("404", "NoSuchBucket", "NotFound"):
                raise self._error("the bucket", exc) from None
        try:
            self._s3.create_bucket(Bucket=self.location.bucket)
        except ClientError as exc:
            if exc.response.get("Error", {}).get("Code") not in (
                "BucketAlreadyOwnedByYou",
                "BucketAlreadyExists",
            ):
                raise self._error("the bucket", exc) from None

    def _error(self, what: str, exc: Exception) -> MapStoreError:
        where = f"s3://{self.location.bucket}/{self.location.prefix}"
        return MapStoreError(f"map store {where}: {what}: {type(exc).__name__}: {exc}")

    def put_file(self, map_id: str, relpath: str, local: Path) -> None:
        try:
            self._s3.upload_file(str(local), self.location.bucket, self._key(map_id, f"files/{relpath}"))
        except Exception as exc:  # noqa: BLE001 - botocore's errors have no common base worth naming
            raise self._error(f"putting {relpath}", exc) from None

    def get_file(self, map_id: str, relpath: str, local: Path) -> bool:
        """Download to ``local`` (via a temporary name); False when the store has no such file."""
        from botocore.exceptions import ClientError

        temporary = local.with_name(f".{local.name}.part-{uuid.uuid4().hex[:8]}")
        local.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._s3.download_file(
                self.location.bucket, self._key(map_id, f"files/{relpath}"), str(temporary)
            )
        except ClientError as exc:
            temporary.unlink(missing_ok=True)
            if exc.response.get("Error", {}).get("Code") in ("404", "NoSuchKey", "NotFound"):
                return False
            raise self._error(f"getting {relpath}", exc) from None
        except Exception as exc:  # noqa: BLE001
            temporary.unlink(missing_ok=True)
            raise self._error(f"getting {relpath}", exc) from None
        os.replace(temporary, local)
        return True

    def put_blob(self, map_id: str, record: FileEntry, local: Path) -> None:
        """Put a published file under its SHA-256 (skipped when the store has it at that size)."""
        from botocore.exceptions import ClientError

        key = self._key(map_id, f"blobs/{record.sha256}")
        try:
            head = self._s3.head_object(Bucket=self.location.bucket, Key=key)
            if int(head["ContentLength"]) == record.size_bytes:
                return
        except ClientError:
            pass  # absent: put it
        try:
            self._s3.upload_file(str(local), self.location.bucket, key)
        except Exception as exc:  # noqa: BLE001
            raise self._error(f"putting {record.path}", exc) from None

    def get_blob(self, map_id: str, record: FileEntry, local: Path) -> None:
        """Download a published file to ``local``, checking its size and SHA-256 against the map's row."""
        key = self._key(map_id, f"blobs/{record.sha256}")
        digest, size = hashlib.sha256(), 0
        local.parent.mkdir(parents=True, exist_ok=True)
        try:
            body = self._s3.get_object(Bucket=self.location.bucket, Key=key)["Body"]
            with local.open("wb") as handle:
                for chunk in body.iter_chunks(CHUNK_BYTES):
                    digest.update(chunk)
                    size += len(chunk)
                    handle.write(chunk)
        except Exception as exc:  # noqa: BLE001
            raise self._error(f"getting {record.path}", exc) from None
        if size != record.size_bytes or digest.hexdigest() != record.sha256:
            raise MapStoreError(
                f"{record.path} in the map store is {size} bytes with SHA-256 {digest.hexdigest()[:12]}..., "
                f"the map's rows say {record.size_bytes} bytes and {record.sha256[:12]}...",
                source=f"map {map_id}",
            )

    def keys(self, map_id: str, under: str = "") -> list[str]:
        """Every key of the map (under a sub-prefix such as ``files/upload/``)."""
        keys: list[str] = []
        paginator = self._s3.get_paginator("list_objects_v2")
        try:
            for page in paginator.paginate(Bucket=self.location.bucket, Prefix=self._key(map_id, under)):
                keys += [item["Key"] for item in page.get("Contents", [])]
        except Exception as exc:  # noqa: BLE001
            raise self._error("listing", exc) from None
        return keys

    def delete(self, map_id: str, under: str = "") -> int:
        """Delete the map's keys (all, or under a sub-prefix); how many."""
        keys = self.keys(map_id, under)
        try:
            for start in range(0, len(keys), 1000):
                batch = [{"Key": k} for k in keys[start : start + 1000]]
                self._s3.delete_objects(Bucket=self.location.bucket, Delete={"Objects": batch, "Quiet": True})
        except Exception as exc:  # noqa: BLE001
            raise self._error("deleting", exc) from None
        return len(keys)


def _add_content_md5(request: Any, **_: Any) -> None:
    """Give a DeleteObjects request the Content-MD5 header the S3 API defines for it."""
    import base64

    body = request.body if isinstance(request.body, bytes) else str(request.body or "").encode()
    request.headers["Content-MD5"] = base64.b64encode(hashlib.md5(body).digest()).decode()  # noqa: S324


def open_map_store(url: str | None, endpoint_url: str | None = None, ensure: bool = True) -> MapStore:
    """The store a settings' ``map_store`` names ("" / None: the shared data directory); with ``ensure``
    an S3 bucket is created if missing (else call ``ensure_bucket`` before first use)."""
    if not url:
        return SharedDirectoryStore()
    store = S3MapStore(url, endpoint_url)
    if ensure:
        store.ensure_bucket()
    return store


# ---- what the service and the workers do with a store ----------------------------------------------------
def put_files(store: MapStore, map_id: str, map_dir: Path, relpaths: Iterable[str]) -> None:
    """Put job inputs or previews (paths relative to the map's directory)."""
    if store.shared:
        return
    for relpath in relpaths:
        store.put_file(map_id, relpath, map_dir / relpath)


def get_missing_files(store: MapStore, map_id: str, map_dir: Path, relpaths: Iterable[str]) -> None:
    """Fetch job inputs this process does not have (a worker on another host than the replica)."""
    for relpath in relpaths:
        if not (map_dir / relpath).is_file() and not store.get_file(map_id, relpath, map_dir / relpath):
            raise MapStoreError(f"{relpath} is neither here nor in the map store", source=f"map {map_id}")


def publish_database(
    store: MapStore, map_id: str, map_dir: Path, records: Sequence[FileEntry], remember: bool = True
) -> None:
    """Put a database this process built (its rows ``records``, under ``map_dir``) and, with ``remember``,
    record it as this copy's (an adaptation puts its staged tree, and remembers it once swapped in)."""
    if store.shared:
        return
    _in_parallel(lambda record: store.put_blob(map_id, record, map_dir / record.path), records)
    if remember:
        remember_database(store, map_dir, records)


def remember_database(store: MapStore, map_dir: Path, records: Sequence[FileEntry]) -> None:
    """Record that ``map_dir/db`` holds exactly ``records`` (a later fetch of the same rows does nothing)."""
    if not store.shared:
        _write_marker(map_dir, records)


def fetch_database(store: MapStore, map_id: str, map_dir: Path, records: Sequence[FileEntry]) -> bool:
    """Make ``map_dir/db`` hold exactly the files ``records`` list; True when something was fetched.

    Files this copy already holds at the same SHA-256 are hard-linked into the new tree, the rest are
    downloaded and checked; the tree replaces the old one in one rename."""
    if store.shared or not records:
        return False
    wanted = {r.path: r.sha256 for r in records}
    have = _read_marker(map_dir)
    if have == wanted and all(_has_size(map_dir / r.path, r.size_bytes) for r in records):
        return False
    database = map_dir / records[0].path.split("/", 1)[0]
    staging = map_dir / f".{database.name}.fetch-{uuid.uuid4().hex[:8]}"
    missing = []
    try:
        for record in records:
            inside = record.path.split("/", 1)[1]
            target, current = staging / inside, map_dir / record.path
            target.parent.mkdir(parents=True, exist_ok=True)
            if have.get(record.path) == record.sha256 and _has_size(current, record.size_bytes):
                _link_or_copy(current, target)
            else:
                missing.append((record, target))
        _in_parallel(lambda item: store.get_blob(map_id, *item), missing)
        publish_directory(staging, database, overwrite=True)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    _write_marker(map_dir, records)
    log.info(
        "map %s: %d files fetched from the map store, %d kept",
        map_id,
        len(missing),
        len(records) - len(missing),
    )
    return True


def _in_parallel(transfer: Callable[[Any], None], items: Sequence[Any]) -> None:
    """Run the transfers TRANSFER_THREADS at a time (an object store's latency, not its bandwidth, is what
    one stream waits on); the first failure is raised once all have ended."""
    if len(items) <= 1:
        for item in items:
            transfer(item)
        return
    with ThreadPoolExecutor(min(TRANSFER_THREADS, len(items)), thread_name_prefix="map-store") as pool:
        list(pool.map(transfer, items))


def _has_size(path: Path, size: int) -> bool:
    try:
        return path.stat().st_size == size
    except OSError:
        return False


def _link_or_copy(source: Path, target: Path) -> None:
    try:
        os.link(source, target)
    except OSError:
        shutil.copy2(source, target)


def _read_marker(map_dir: Path) -> dict[str, str]:
    try:
        values = json.loads((map_dir / FETCHED_MARKER).read_text())
    except (OSError, ValueError):
        return {}
    return values if isinstance(values, dict) else {}


def _write_marker(map_dir: Path, records: Sequence[FileEntry]) -> None:
    temporary = map_dir / f"{FETCHED_MARKER}.tmp"
    temporary.write_text(json.dumps({r.path: r.sha256 for r in records}, sort_keys=True))
    os.replace(temporary, map_dir / FETCHED_MARKER)
