"""What an operator watches: Prometheus ``/metrics`` and one structured log line per request.

* ``RequestObserver`` (pure ASGI middleware) gives every request an id (the client's
  ``X-Request-ID`` when it is a sane token, else a new one), echoes it in the answer, times the
  request, counts it by method, route template and status, and logs one line for it.
* ``/metrics`` renders one registry per app (tests build many apps in one process): the
  request metrics above, plus a collector that reads the service's own counters at scrape
  time: frames ingested, keyframes added, relocalizations by outcome (and the candidate places
  whose geometry they measured, and the answers it moved), seconds and frames per
  pipeline stage (decode, flow, VO net, essential refinement, encoder, database, index), the
  vectors each loaded index holds, and the map-building worker's lag per map.
* ``JsonFormatter`` makes every log record one JSON object (``--log-format json``, the
  default of ``atdn serve``); ``--log-format text`` keeps the human format.
"""

from __future__ import annotations

import json
import logging
import re
import time
import uuid
from collections.abc import Iterator
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Histogram, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.db import repositories as repo
from app.services.container import Services

log = logging.getLogger("atdn.request")

_REQUEST_ID = re.compile(r"^[A-Za-z0-9._:-]{1,128}$")


class JsonFormatter(logging.Formatter):
    """One JSON object a line: time, level, logger, message, and the record's extra fields."""

    _skip = frozenset(vars(logging.LogRecord("", 0, "", 0, "", None, None))) | {"message", "asctime", "color_message"}

    def format(self, record: logging.LogRecord) -> str:
        out: dict[str, Any] = {
            "ts": round(record.created, 3),
            "level": record.levelname.lower(),
            "logger": record.name,
            "message": record.getMessage(),
        }
        out.update({k: v for k, v in vars(record).items() if k not in self._skip})
        if record.exc_info:
            out["exception"] = self.formatException(record.exc_info)
        return json.dumps(out, default=str)


def configure_logging(fmt: str, level: str = "info") -> None:
    """Root logging as JSON lines (``json``) or the plain text format (``text``)."""
    handler = logging.StreamHandler()
    handler.setFormatter(
        JsonFormatter() if fmt == "json" else logging.Formatter("%(asctime)s %(levelname)s %(name)s %(message)s")
    )
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level.upper())


class RequestMetrics:
    """The request counters and histograms of one app, in its own registry."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter(
            "atdn_http_requests", "HTTP requests", ["method", "route", "status"], registry=self.registry
        )
        self.latency = Histogram(
            "atdn_http_request_seconds",
            "HTTP request latency",
            ["method", "route"],
            buckets=(0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30),
            registry=self.registry,
        )

    def attach(self, services: Services) -> None:
        self.registry.register(_ServiceCollector(services))

    def render(self) -> bytes:
        return generate_latest(self.registry)


class _ServiceCollector:
    """Reads the service's counters, stage timings, index sizes and worker lag at scrape time."""

    def __init__(self, services: Services) -> None:
        self.services = services

    def describe(self) -> list[Metric]:
        return []  # no describe at registration: collect() reads the live service

    def collect(self) -> Iterator[Metric]:
        c = self.services.counters
        yield CounterMetricFamily("atdn_frames_ingested", "Frames stored by uploads", value=c.frames_ingested)
        yield CounterMetricFamily("atdn_keyframes_added", "Keyframes stored by uploads", value=c.keyframes_added)
        reloc = CounterMetricFamily("atdn_relocalizations", "Relocalization answers by outcome", labels=["outcome"])
        for outcome in ("match", "outlier"):
            reloc.add_metric([outcome], c.relocalizations.get(outcome, 0))
        yield reloc
        yield CounterMetricFamily(
            "atdn_reloc_places_verified", "Candidate places whose geometry queries measured", value=c.places_verified
        )
        yield CounterMetricFamily(
            "atdn_reloc_answers_moved",
            "Relocalization answers the geometry moved off the embedding's best match",
            value=c.answers_moved,
        )
        yield CounterMetricFamily(
            "atdn_reloc_pairs_equalized",
            "Relocalization pairs that found their correspondences only on equalized images (other light)",
            value=c.pairs_equalized,
        )
        seconds = CounterMetricFamily("atdn_stage_seconds", "Seconds spent per pipeline stage", labels=["stage"])
        frames = CounterMetricFamily("atdn_stage_frames", "Frames through each pipeline stage", labels=["stage"])
        stage_s, counts = self.services.pipeline.times.snapshot()
        vo_stats = self.services.pipeline.vo_stats()
        stages = {**stage_s, **{f"vo_{k}": v for k, v in vo_stats.items()}}
        for stage, value in sorted(stages.items()):
            seconds.add_metric([stage], value)
        for stage, count in sorted(counts.items()):
            frames.add_metric([stage], count)
        yield seconds
        yield frames
        queued = GaugeMetricFamily(
            "atdn_inference_waiting", "Callers queued now for each inference lane, behind its holder", labels=["lane"]
        )
        for lane in self.services.pipeline.lanes():
            queued.add_metric([lane.name], lane.waiting)
        yield queued
        images = self.services.keyframe_images
        reads = CounterMetricFamily(
            "atdn_keyframe_image_reads", "Keyframe images asked of the decoded-image cache", labels=["outcome"]
        )
        reads.add_metric(["hit"], images.hits)
        reads.add_metric(["miss"], images.misses)
        yield reads
        views = self.services.lens_views
        yield CounterMetricFamily(
            "atdn_lens_view_builds",
            "Background builds and catch-ups of maps' views through narrow query lenses",
            value=views.stats.builds,
        )
        yield CounterMetricFamily(
            "atdn_lens_view_keyframes_embedded",
            "Keyframes embedded into lens views, builds and catch-ups",
            value=views.stats.keyframes_embedded,
        )
        served = CounterMetricFamily(
            "atdn_lens_view_queries",
            "Narrow-lens queries, by whether their view was ready (view) or still being built (pending)",
            labels=["outcome"],
        )
        for outcome in ("view", "pending"):
            served.add_metric([outcome], views.stats.queries.get(outcome, 0))
        yield served
        sizes = GaugeMetricFamily("atdn_index_vectors", "Vectors in each loaded map index", labels=["map_id"])
        for map_id, n in sorted(self.services.index.sizes().items()):
            sizes.add_metric([str(map_id)], n)
        yield sizes
        lag = GaugeMetricFamily(
            "atdn_worker_lag_keyframes", "Keyframes the map-building worker has not processed", labels=["map_id"]
        )
        try:
            with self.services.sessions() as db:
                lags = repo.builder_lags(db)
        except Exception:  # a scrape must not fail because the database hiccups
            lags = {}
        for map_id, n in sorted(lags.items()):
            lag.add_metric([str(map_id)], n)
        yield lag


class RequestObserver:
    """ASGI middleware: request id, timing, per-route metrics and one log line per request."""

    def __init__(self, app: ASGIApp, *, metrics: RequestMetrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        given = dict(scope.get("headers") or []).get(b"x-request-id", b"").decode("latin-1")
        request_id = given if _REQUEST_ID.match(given) else uuid.uuid4().hex
        status = 500
        t0 = time.perf_counter()

        async def observed_send(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
                message = {**message, "headers": [*message.get("headers", []), (b"x-request-id", request_id.encode())]}
            await send(message)

        try:
            await self.app(scope, receive, observed_send)
        finally:
            seconds = time.perf_counter() - t0
            route = getattr(scope.get("route"), "path", None) or "unmatched"  # the template, not the ids
            method = scope.get("method", "")
            self.metrics.requests.labels(method, route, str(status)).inc()
            self.metrics.latency.labels(method, route).observe(seconds)
            log.info(
                "%s %s %d %.1f ms",
                method,
                scope.get("path", ""),
                status,
                seconds * 1000,
                extra={
                    "request_id": request_id,
                    "method": method,
                    "path": scope.get("path", ""),
                    "route": route,
                    "status": status,
                    "ms": round(seconds * 1000, 2),
                    "client": (scope.get("client") or ("", 0))[0],
                },
            )
