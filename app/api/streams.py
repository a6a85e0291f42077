"""Streamed multi-frame queries: each robot stream's recent frames, matched once, for later joint solves.

A frame's compact view traces (app.localization.multiframe.compact_traces) and its own retrieval ranking
are kept per (map, model, stream), so that a later request naming the frame adds its correspondences
without matching it again, and its ranking supports that request's retrieval (app/retrieval/sequence.py). The
cache is per process and bounded (streams, frames per stream, age); a frame it no longer holds, or one that
went to another replica, is reported missing and the answer uses the frames that remain."""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

from app.io.types import PinholeCamera
from app.localization.pipeline import ViewTrace
from app.types import Candidate

StreamKey = tuple[str, str | None, str]  # (map id, model sha256 or None, stream id)


@dataclass(frozen=True)
class StreamedFrame:
    camera: PinholeCamera
    traces: list[ViewTrace]
    ranked: list[Candidate]  # the frame's own retrieval ranking (later frames fuse with it; [] tracking)
    stored_at: float  # the cache clock's time of put


class StreamCache:
    """Thread-safe LRU over streams; each stream keeps its newest ``max_frames`` frames for ``ttl_s``."""

    def __init__(
        self,
        max_streams: int,
        max_frames: int,
        ttl_s: float,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.max_streams, self.max_frames, self.ttl_s = max_streams, max_frames, ttl_s
        self._clock = clock
        self._streams: OrderedDict[StreamKey, OrderedDict[str, StreamedFrame]] = OrderedDict()
        self._lock = threading.Lock()

    def put(
        self,
        key: StreamKey,
        frame: str,
        camera: PinholeCamera,
        traces: list[ViewTrace],
        ranked: list[Candidate] | None = None,
    ) -> None:
        with self._lock:
            frames = self._streams.pop(key, None) or OrderedDict()
            frames.pop(frame, None)
            frames[frame] = StreamedFrame(camera, traces, list(ranked or []), self._clock())
            while len(frames) > self.max_frames:
                frames.popitem(last=False)
            self._streams[key] = frames  # the most recently used stream last
            while len(self._streams) > self.max_streams:
                self._streams.popitem(last=False)

    def get(self, key: StreamKey, frames: list[str]) -> dict[str, StreamedFrame]:
        """The named frames the stream still holds (younger than ttl_s), by name."""
        with self._lock:
            held = self._streams.get(key)
            if held is None:
                return {}
            now = self._clock()
            for name in [name for name, f in held.items() if now - f.stored_at > self.ttl_s]:
                del held[name]
            return {name: held[name] for name in frames if name in held}

    def drop_map(self, map_id: str) -> None:
        """Forget every stream of a map (deleted or re-published)."""
        with self._lock:
            for key in [key for key in self._streams if key[0] == map_id]:
                del self._streams[key]

    def __len__(self) -> int:
        with self._lock:
            return len(self._streams)
