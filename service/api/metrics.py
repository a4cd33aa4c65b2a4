"""Prometheus metrics of one server process, in a registry of its own (several apps can live in
one process, as in the tests, without clashing in the global registry).

With `--workers N` each worker keeps and serves its own figures.
"""

from __future__ import annotations

from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    generate_latest,
)

# Seconds: from a millisecond health call to a multi-second registration of a large scan.
LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0,
                   120.0)
# Bytes: a health call's empty body up to the default 64 MiB limit.
SIZE_BUCKETS = (0, 1 << 10, 16 << 10, 128 << 10, 512 << 10, 1 << 20, 4 << 20, 16 << 20, 64 << 20, 256 << 20)
POINT_BUCKETS = (100, 1_000, 5_000, 10_000, 20_000, 50_000, 100_000, 300_000, 1_000_000, 2_000_000)


class ApiMetrics:
    """The figures /metrics exposes; `render()` gives the text exposition and its content type."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        registry = self.registry
        self.requests = Counter("amr_http_requests", "HTTP requests by route template, method and status code",
                                ["route", "method", "status"], registry=registry)
        self.errors = Counter("amr_http_errors", "error responses by error code", ["code"], registry=registry)
        self.request_seconds = Histogram("amr_http_request_duration_seconds", "HTTP request latency by route",
                                         ["route"], buckets=LATENCY_BUCKETS, registry=registry)
        self.in_flight = Gauge("amr_http_requests_in_flight", "HTTP requests being handled", registry=registry)
        self.request_bytes = Histogram("amr_http_request_body_bytes", "request body sizes by route", ["route"],
                                       buckets=SIZE_BUCKETS, registry=registry)
        # Figures of a registration carry the model that ran it: models differ in cost and quality.
        self.stage_seconds = Histogram("amr_registration_stage_seconds",
                                       "registration latency per model and stage (decode, queue, encode, chain, "
                                       "refine, total)", ["model", "stage"], buckets=LATENCY_BUCKETS,
                                       registry=registry)
        self.step_seconds = Histogram("amr_registration_step_seconds",
                                      "latency of each chain step per model (0: the prior, k: step model f_k)",
                                      ["model", "step"], buckets=LATENCY_BUCKETS, registry=registry)
        self.cloud_points = Histogram("amr_registration_points", "points per cloud received, per model",
                                      ["model", "cloud"], buckets=POINT_BUCKETS, registry=registry)
        self.registrations = Counter("amr_registrations", "registrations per model that reached it, by outcome "
                                     "(ok or the error code)", ["model", "outcome"], registry=registry)
        self.pending = Gauge("amr_registrations_pending", "registrations admitted and not finished (queued or "
                             "computing)", registry=registry)
        self.running = Gauge("amr_registrations_running", "registrations computing now", registry=registry)
        self.rejected = Counter("amr_registrations_rejected", "registrations refused because the queue was full",
                                registry=registry)
        self.ready = Gauge("amr_model_ready", "1 once the model's bundle is loaded and warmed", ["model"],
                           registry=registry)

    def observe_registration(self, model: str, timings: dict[str, float], steps: list[dict],
                             num_points: dict[str, int]) -> None:
        """model: its name; timings: stage name + "_s" -> seconds; steps: the response's per-step dicts."""
        for key, seconds in timings.items():
            self.stage_seconds.labels(model, key.removesuffix("_s")).observe(seconds)
        for step in steps:
            self.step_seconds.labels(model, str(step["step"])).observe(step["time_s"])
        for cloud, count in num_points.items():
            self.cloud_points.labels(model, cloud).observe(count)

    def render(self) -> tuple[bytes, str]:
        return generate_latest(self.registry), CONTENT_TYPE_LATEST
