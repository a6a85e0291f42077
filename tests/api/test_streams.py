"""The stream cache behind multi-frame queries: per (map, model, stream), bounded in streams, frames, age."""

from __future__ import annotations

import numpy as np

from app.api.streams import StreamCache
from app.io.types import PinholeCamera
from app.localization.matching import Matches
from app.localization.multiframe import compact_traces
from app.localization.pipeline import ViewTrace, gather
from app.localization.views import ViewImage

CAMERA = PinholeCamera(64, 48, 50.0, 50.0, 32.0, 24.0)


class Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_frames_are_kept_per_stream_newest_first_out_of_room_and_expire():
    clock = Clock()
    cache = StreamCache(max_streams=2, max_frames=3, ttl_s=10.0, clock=clock)
    a, b, c = ("map", None, "a"), ("map", None, "b"), ("map", None, "c")
    for i in range(5):
        cache.put(a, str(i), CAMERA, [])
    assert sorted(cache.get(a, [str(i) for i in range(5)])) == ["2", "3", "4"]  # the newest 3
    assert cache.get(("other-map", None, "a"), ["4"]) == {}  # streams are per map
    assert cache.get(("map", "model-2", "a"), ["4"]) == {}  # and per model
    cache.put(b, "0", CAMERA, [])
    cache.put(a, "5", CAMERA, [])  # writing makes a the most recent stream
    cache.put(c, "0", CAMERA, [])  # a third stream evicts the least recently written: b
    assert cache.get(b, ["0"]) == {} and set(cache.get(a, ["4", "5"])) == {"4", "5"} and len(cache) == 2
    clock.now = 10.5
    cache.put(a, "6", CAMERA, [])
    assert set(cache.get(a, ["4", "5", "6"])) == {"6"}  # older than ttl_s
    cache.drop_map("map")
    assert len(cache) == 0 and cache.get(a, ["6"]) == {}


def test_compact_traces_keep_exactly_what_the_joint_solve_reads():
    rng = np.random.default_rng(0)
    n = 40
    kept = rng.uniform(size=n) < 0.6
    point_ids = np.where(kept, rng.integers(0, 1000, n), -1)
    positions = np.where(kept[:, None], rng.normal(size=(n, 3)), np.nan)
    matches = Matches(
        rng.uniform(0, 60, (n, 2)),
        rng.uniform(0, 60, (n, 2)),
        rng.uniform(size=n).astype(np.float32),
        np.ones(n, np.int8),
    )
    viewpoint = np.eye(4)
    view = ViewImage(np.zeros((480, 480), np.uint8), np.zeros((480, 480), np.int32), viewpoint=viewpoint)
    trace = ViewTrace(view, None, matches, point_ids, kept, positions)
    (compact,) = compact_traces([trace])
    full, small = gather([trace]), gather([compact])
    np.testing.assert_array_equal(full.query_xy, small.query_xy)
    np.testing.assert_array_equal(full.point_ids, small.point_ids)
    np.testing.assert_array_equal(full.positions, small.positions)
    assert compact.view.image.size == 0 and compact.view.point_index.size == 0  # no window image kept
    assert compact.view.viewpoint is viewpoint and len(compact.point_ids) == int(kept.sum())
    assert len(compact.matches) == int(kept.sum()) < n  # the unlifted matches are left out
