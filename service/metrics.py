"""Prometheus metrics (one registry per app, so several apps can live in one process): requests by route
and status, latency split into queue / inference / encode (and mesh), batch sizes, in-flight requests and
queue depth."""

from __future__ import annotations

import time

from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from starlette.types import ASGIApp, Message, Receive, Scope, Send

LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0)


class Metrics:
    def __init__(self, max_batch: int = 8):
        r = self.registry = CollectorRegistry(auto_describe=True)
        self.requests = Counter("closet_http_requests", "HTTP requests by route template, method and status",
                                ["route", "method", "status"], registry=r)
        self.latency = Histogram("closet_http_request_duration_seconds", "Request latency, arrival to last byte",
                                 ["route"], buckets=LATENCY_BUCKETS, registry=r)
        self.in_flight = Gauge("closet_http_requests_in_flight", "Requests being handled", registry=r)
        self.queue_wait = Histogram("closet_queue_wait_seconds", "Time a job waited for a batch", ["outfit"],
                                    buckets=LATENCY_BUCKETS, registry=r)
        self.inference = Histogram("closet_inference_seconds", "Compute time of one batch (body + clothe)",
                                   ["outfit"], buckets=LATENCY_BUCKETS, registry=r)
        self.encode = Histogram("closet_encode_seconds", "Time to encode a response body", ["format"],
                                buckets=LATENCY_BUCKETS, registry=r)
        self.mesh = Histogram("closet_mesh_seconds", "Poisson reconstruction time", buckets=LATENCY_BUCKETS, registry=r)
        sizes = sorted({1, 2, 4, 8, 16, 32, 64, max_batch})
        self.batch_size = Histogram("closet_batch_size", "Poses per model call", ["outfit"],
                                    buckets=tuple(float(s) for s in sizes), registry=r)
        self.queue_depth = Gauge("closet_queue_depth", "Jobs waiting for a batch", ["outfit"], registry=r)
        self.rejected = Counter("closet_rejected", "Requests refused before compute", ["outfit", "reason"], registry=r)
        self.runtime = Gauge("closet_outfit_runtime", "1 for the runtime and precision each outfit runs at",
                             ["outfit", "runtime", "precision"], registry=r)
        self.ready = Gauge("closet_ready", "1 when warm and not draining", registry=r)
        # pose streaming (routes_stream)
        self.stream_connections = Gauge("closet_stream_connections", "Open pose-stream sockets", registry=r)
        self.stream_frames = Counter("closet_stream_frames", "Clothed frames sent on pose streams", ["outfit"], registry=r)
        self.stream_dropped = Counter("closet_stream_dropped", "Stream poses replaced by a newer one before they were "
                                      "clothed, or over the message rate", ["outfit"], registry=r)
        self.stream_errors = Counter("closet_stream_errors", "Error messages sent on pose streams", ["code"], registry=r)
        self.stream_latency = Histogram("closet_stream_latency_seconds", "Stream pose arrival to its frame sent",
                                        ["outfit"], buckets=LATENCY_BUCKETS, registry=r)
        # animation jobs: closet.service.jobs.JobRunner sets these gauges' functions (read at each scrape)
        self.jobs = Gauge("closet_jobs", "Animation jobs by state", ["state"], registry=r)
        self.jobs_disk_bytes = Gauge("closet_jobs_disk_bytes", "Bytes the jobs take on disk (unfinished jobs at "
                                     "their expected size)", registry=r)
        self.jobs_frames_per_second = Gauge("closet_jobs_frames_per_second", "Frames per second of the running "
                                            "jobs together", registry=r)
        self.jobs_frames = Gauge("closet_jobs_frames_computed", "Frames computed by job processes since the start",
                                 registry=r)
        self.jobs_uploads = Gauge("closet_jobs_uploads_in_progress", "Job uploads being received", registry=r)

    def observer(self, outfit: str):
        wait, inf, size = self.queue_wait.labels(outfit), self.inference.labels(outfit), self.batch_size.labels(outfit)

        def observe(poses: int, compute_s: float, queue_s) -> None:
            size.observe(poses)
            inf.observe(compute_s)
            for q in queue_s:
                wait.observe(q)

        return observe

    def render(self) -> tuple[bytes, str]:
        return generate_latest(self.registry), CONTENT_TYPE_LATEST


class MetricsMiddleware:
    """Pure ASGI (no BaseHTTPMiddleware overhead): counts requests by *route template* (bounded labels)."""

    def __init__(self, app: ASGIApp, metrics: Metrics):
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        m = self.metrics
        status = 500
        t0 = time.perf_counter()

        async def send_wrapper(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        m.in_flight.inc()
        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            m.in_flight.dec()
            route = scope.get("route")
            path = getattr(route, "path", None) or "unmatched"
            m.requests.labels(path, scope.get("method", ""), str(status)).inc()
            m.latency.labels(path).observe(time.perf_counter() - t0)
