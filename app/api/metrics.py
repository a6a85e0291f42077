"""Prometheus metrics of one service instance, in its own registry (several apps can share a process).

Routes are labelled by their template, never the raw path, so map ids do not blow up the label space.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

from prometheus_client import (
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    disable_created_metrics,
    generate_latest,
)
from prometheus_client.core import GaugeMetricFamily
from starlette.routing import Mount

log = logging.getLogger(__name__)

LATENCY_BUCKETS_S = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 1.5, 2.5, 5.0, 10.0, 30.0, 60.0)


# Timings that are parts of another one (retrieval's sub-stages) or the sum of all (total): kept out of the
# stage histogram so that its stages add up; total has its own histogram.
NESTED_STAGES = frozenset({"total", "retrieval_index", "retrieval_features", "retrieval_search"})


class _DatabaseCollector:
    """Jobs by state, maps by status and readiness, read from the database at scrape time."""

    def __init__(
        self,
        job_counts: Callable[[], dict[str, int]],
        map_counts: Callable[[], dict[str, int]],
        readiness: Callable[[], dict[str, str]] | None = None,
    ) -> None:
        self._job_counts, self._map_counts, self._readiness = job_counts, map_counts, readiness

    def collect(self):
        jobs = GaugeMetricFamily("lidar_reloc_ingest_jobs", "Ingest jobs by state.", labels=["state"])
        maps = GaugeMetricFamily("lidar_reloc_maps", "Maps by status.", labels=["status"])
        try:
            for state, n in self._job_counts().items():
                jobs.add_metric([state], n)
            for status, n in self._map_counts().items():
                maps.add_metric([status], n)
        except Exception as exc:  # noqa: BLE001 - a scrape must not fail because the database is busy
            log.warning("metrics: database counts unavailable (%s)", exc)
        yield jobs
        yield maps
        if self._readiness is not None:
            ready = GaugeMetricFamily(
                "lidar_reloc_ready", "1 when /readyz would answer ready, else 0.", labels=["check"]
            )
            checks = self._readiness()
            for check, value in checks.items():
                ready.add_metric([check], 1.0 if value == "ok" else 0.0)
            ready.add_metric(["all"], 1.0 if all(v == "ok" for v in checks.values()) else 0.0)
            yield ready


class ServiceMetrics:
    def __init__(self) -> None:
        disable_created_metrics()  # *_created series only add noise to every scrape
        self.registry = CollectorRegistry()
        r = self.registry
        self.requests = Counter(
            "lidar_reloc_http_requests",
            "HTTP requests by route and status.",
            ["method", "route", "status"],
            registry=r,
        )
        self.request_latency = Histogram(
            "lidar_reloc_http_request_duration_seconds",
            "HTTP request latency by route.",
            ["method", "route"],
            buckets=LATENCY_BUCKETS_S,
            registry=r,
        )
        self.relocalizations = Counter(
            "lidar_reloc_relocalizations",
            "Relocalization outcomes.",
            ["mode", "status", "reason"],
            registry=r,
        )
        self.relocalization_latency = Histogram(
            "lidar_reloc_relocalization_seconds",
            "Relocalization latency (the pipeline's total, without upload and decoding) by mode.",
            ["mode"],
            buckets=LATENCY_BUCKETS_S,
            registry=r,
        )
        self.stage_latency = Histogram(
            "lidar_reloc_relocalization_stage_seconds",
            "Per-stage relocalization latency; the stages do not overlap (decode, map_load, preprocess, "
            "retrieval or tracking_views, views, matching, lifting, pnp, rivals, ...).",
            ["stage"],
            buckets=LATENCY_BUCKETS_S,
            registry=r,
        )
        self.rejected = Counter(
            "lidar_reloc_relocalizations_rejected", "Relocalizations refused with 503 (overload).", registry=r
        )
        self.running = Gauge(
            "lidar_reloc_relocalizations_running", "Relocalizations running now.", registry=r
        )
        self.queued = Gauge(
            "lidar_reloc_relocalizations_queued", "Relocalizations waiting for a slot.", registry=r
        )
        self.maps_loaded = Gauge("lidar_reloc_maps_loaded", "Maps held in memory.", registry=r)

    def watch(self, gate, loaded_count: Callable[[], int], job_counts, map_counts, readiness=None) -> None:
        self.running.set_function(lambda: gate.running)
        self.queued.set_function(lambda: gate.waiting)
        self.maps_loaded.set_function(loaded_count)
        self.registry.register(_DatabaseCollector(job_counts, map_counts, readiness))

    def observe_relocalization(
        self, status: str, reason: str | None, timings_ms: dict[str, float], mode: str = "global"
    ) -> None:
        self.relocalizations.labels(mode=mode, status=status, reason=reason or "").inc()
        if "total" in timings_ms:
            self.relocalization_latency.labels(mode=mode).observe(timings_ms["total"] / 1000.0)
        for stage, ms in timings_ms.items():
            if stage not in NESTED_STAGES:
                self.stage_latency.labels(stage=stage).observe(ms / 1000.0)

    def render(self) -> bytes:
        return generate_latest(self.registry)


def route_label(scope) -> str:
    """The template of the route that answered, "unmatched" where none did.

    Routes added with ``add_route`` (/openapi.json) and mounts leave no ``scope["route"]``, only their
    ``endpoint``: the app's route holding that endpoint names them."""
    path = getattr(scope.get("route"), "path", None)
    if path:
        return path
    endpoint = scope.get("endpoint")
    if endpoint is not None:
        for route in getattr(scope.get("app"), "routes", ()):
            if getattr(route, "endpoint", None) is endpoint or (
                isinstance(route, Mount) and route.app is endpoint
            ):
                return route.path
    return "unmatched"


class MetricsMiddleware:
    """Counts every HTTP request by method, route template and status."""

    def __init__(self, app, metrics: ServiceMetrics) -> None:
        self.app, self.metrics = app, metrics

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = time.perf_counter()
        status = {"code": 500}

        async def recording_send(message):
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, recording_send)
        finally:
            template = route_label(scope)
            method = scope.get("method", "")
            self.metrics.requests.labels(method=method, route=template, status=str(status["code"])).inc()
            self.metrics.request_latency.labels(method=method, route=template).observe(
                time.perf_counter() - started
            )
