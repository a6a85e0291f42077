"""Maps held in memory between requests: an LRU of (MapDatabase, Relocalizer) per map id.

Why a lock per map id: loading costs seconds, so concurrent requests load a map once.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections import OrderedDict
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from app.errors import MapDatabaseError
from app.localization.pipeline import Relocalizer
from app.mapdb import MapDatabase
from app.storage.jobs import DATABASE_DIR, map_relocalizer
from app.storage.mapstore import MapStore, MapStoreError, SharedDirectoryStore, fetch_database
from app.storage.repository import Repository

log = logging.getLogger(__name__)


@dataclass
class LoadedMap:
    map_id: str
    database: MapDatabase
    relocalizer: Relocalizer
    load_seconds: float
    disk_bytes: int
    file_stats: dict[str, tuple[int, int, int]] = field(default_factory=dict)  # path: (size, mtime_ns, inode)

    @property
    def model_sha256(self) -> str | None:
        """The manifest SHA-256 of the feature model the loaded database was built with (None: bundled)."""
        entry = self.database.manifest.get("feature_model")
        return None if not entry else str(entry["manifest_sha256"])


ANY_MODEL = object()  # MapRegistry.get: serve the loaded map whatever model it was built with


class MapRegistry:
    def __init__(
        self,
        repository: Repository,
        data_dir: Path,
        capacity: int,
        threads: int | None = None,
        verify: bool = True,
        store: MapStore | None = None,
    ) -> None:
        self._repository, self._data_dir, self._capacity = repository, Path(data_dir), capacity
        self._verify = verify
        self._store: MapStore = store or SharedDirectoryStore()  # S3: this data directory is a cache
        self._threads = threads  # of the feature backends (app.features.get_backend's cache shares them)
        self._entries: OrderedDict[str, LoadedMap] = OrderedDict()
        self._lock = threading.Lock()
        self._load_locks: dict[str, threading.Lock] = {}

    def __len__(self) -> int:
        with self._lock:
            return len(self._entries)

    def loaded_ids(self) -> list[str]:
        with self._lock:
            return list(self._entries)

    def get(self, map_id: str, model_sha256: str | None | object = ANY_MODEL) -> LoadedMap:
        """The loaded map, loading it if needed (from a worker thread, never the event loop).

        ``model_sha256``: the feature model the map's row names now (None: bundled); a loaded map built
        with another one is reloaded, so a replica notices an adaptation run elsewhere."""
        with self._lock:
            entry = self._entries.get(map_id)
            if entry is not None and model_sha256 is not ANY_MODEL and entry.model_sha256 != model_sha256:
                log.info("map %s: its feature model changed; reloading", map_id)
                self._entries.pop(map_id)
                entry = None
            if entry is not None:
                self._entries.move_to_end(map_id)
                return entry
            load_lock = self._load_locks.setdefault(map_id, threading.Lock())
        with load_lock:
            with self._lock:
                entry = self._entries.get(map_id)
            if entry is None:
                entry = self._load(map_id)
                with self._lock:
                    self._entries[map_id] = entry
                    while len(self._entries) > self._capacity:
                        evicted, _ = self._entries.popitem(last=False)
                        log.info("map %s evicted from memory (capacity %d)", evicted, self._capacity)
            return entry

    def evict(self, map_id: str) -> None:
        with self._lock:
            self._entries.pop(map_id, None)
            self._load_locks.pop(map_id, None)

    @contextmanager
    def exclusive(self, map_id: str) -> Iterator[None]:
        """Evict the map and hold its load lock for the block (e.g. an adaptation's database swap)."""
        with self._lock:
            load_lock = self._load_locks.setdefault(map_id, threading.Lock())
        with load_lock:
            with self._lock:
                self._entries.pop(map_id, None)
            yield

    def _load(self, map_id: str) -> LoadedMap:
        started = time.perf_counter()
        map_dir = self._data_dir / "maps" / map_id
        # Another host built or adapted it: fetch the files its rows list (checked) before opening them.
        try:
            fetch_database(self._store, map_id, map_dir, self._repository.map_files(map_id))
        except MapStoreError as exc:
            if exc.source is not None:  # names the map's file: the client may see it
                raise
            log.error("map %s: %s", map_id, exc)  # the store's address and error stay in the log
            raise MapStoreError(
                "its files could not be fetched from the map store (the service log has why)",
                source=f"map {map_id}",
            ) from None
        database, disk_bytes = self._open_database(map_id, map_dir, self._verify)
        try:
            row = self._repository.get_map(map_id)
            relocalizer = map_relocalizer(database, row.params if row is not None else {}, self._threads)
        except MapDatabaseError as exc:
            raise self._relative_error(map_id, map_dir, exc) from exc
        seconds = time.perf_counter() - started
        log.info("map %s loaded in %.2f s (%d bytes on disk)", map_id, seconds, disk_bytes)
        return LoadedMap(map_id, database, relocalizer, seconds, disk_bytes, self.file_stats(map_id, map_dir))

    def file_stats(self, map_id: str, map_dir: Path) -> dict[str, tuple[int, int, int]]:
        """(size, mtime_ns, inode) of every recorded file (missing: -1s): a cheap change signal."""
        stats = {}
        for row in self._repository.map_files(map_id):
            try:
                st = (map_dir / row.path).stat()
                stats[row.path] = (st.st_size, st.st_mtime_ns, st.st_ino)
            except OSError:
                stats[row.path] = (-1, -1, -1)
        return stats

    def changed_on_disk(self) -> list[str]:
        """Loaded maps with a file changed (size, time or inode) since their load."""
        with self._lock:
            entries = list(self._entries.values())
        return [
            e.map_id
            for e in entries
            if self.file_stats(e.map_id, self._data_dir / "maps" / e.map_id) != e.file_stats
        ]

    def verify_now(self, map_id: str) -> None:
        """Check every file's size and checksum (MapDatabaseError naming the map and the file)."""
        self._open_database(map_id, self._data_dir / "maps" / map_id, verify=True)

    def _open_database(self, map_id: str, map_dir: Path, verify: bool) -> tuple[MapDatabase, int]:
        """(MapDatabase, bytes on disk) after the file and manifest checks (checksums with verify)."""
        disk_bytes = self.verify_files(map_id, map_dir)
        try:
            return MapDatabase.load(map_dir / DATABASE_DIR, verify=verify), disk_bytes
        except MapDatabaseError as exc:
            raise self._relative_error(map_id, map_dir, exc) from exc

    def _relative_error(self, map_id: str, map_dir: Path, exc: MapDatabaseError) -> MapDatabaseError:
        """The error with paths relative to the map's directory: clients see it, not the server's paths."""
        message, source = str(exc), exc.source
        if source == f"map {map_id}":  # already in these terms (verify_files)
            return exc
        map_dirs = [map_dir.resolve(), map_dir]  # the data directory may be given relative
        if source and message.startswith(f"{source}: "):
            message = message[len(source) + 2 :]
            where = Path(source).name
            for directory in map_dirs:
                if Path(source).is_relative_to(directory):
                    where = Path(source).relative_to(directory).as_posix()
                    break
            message = f"{where}: {message}"
        # Paths inside the message (an OSError's text): relative to the map's directory, else hidden.
        for directory in map_dirs:
            message = message.replace(f"{directory}{os.sep}", "").replace(f"{directory}", ".")
        message = message.replace(str(self._data_dir.resolve()), "<data dir>")
        return MapDatabaseError(message, source=f"map {map_id}")

    def verify_files(self, map_id: str, map_dir: Path) -> int:
        """Check every recorded file is present with its size; the total bytes."""
        total = 0
        for row in self._repository.map_files(map_id):
            path = map_dir / row.path
            try:
                size = path.stat().st_size
            except OSError:
                raise MapDatabaseError(f"file missing: {row.path}", source=f"map {map_id}") from None
            if size != row.size_bytes:
                raise MapDatabaseError(
                    f"file {row.path} is {size} bytes, {row.size_bytes} were written at ingest",
                    source=f"map {map_id}",
                )
            total += size
        return total
