"""Prometheus metrics of one service instance, on its own registry (so several apps in one process, as in tests,
do not collide)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest

# Latency buckets from sub-millisecond (explicit models) to seconds (big Langevin batches).
LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)
BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024)


class ServiceMetrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter(
            "irvs_requests_total",
            "Requests answered, by endpoint (route template or zenoh channel) and status code (499: the client "
            "closed the connection before its answer).",
            ["endpoint", "status"],
            registry=self.registry,
        )
        self.latency = Histogram(
            "irvs_request_seconds",
            "Time from arrival to answer, by endpoint and status code.",
            ["endpoint", "status"],
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.batch_rows = Histogram(
            "irvs_batch_rows",
            "Observation rows per sampler call (merged across requests).",
            buckets=BATCH_BUCKETS,
            registry=self.registry,
        )
        self.batch_requests = Histogram(
            "irvs_batch_requests",
            "Requests merged into one sampler call.",
            buckets=BATCH_BUCKETS,
            registry=self.registry,
        )
        self.queue_depth = Gauge(
            "irvs_queue_depth", "Requests waiting for the sampler.", registry=self.registry
        )
        self.sampler_seconds = Histogram(
            "irvs_sampler_seconds",
            "Duration of one sampler call.",
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.rejected = Counter(
            "irvs_rejected_total",
            "Requests refused at once, by reason (queue_full, draining, deadline: the estimated wait exceeds it, work: over the per-request budget).",
            ["reason"],
            registry=self.registry,
        )

        self.dropped = Counter(
            "irvs_dropped_total",
            "Accepted requests answered without being served, by reason (client_gone, deadline, drain).",
            ["reason"],
            registry=self.registry,
        )
        self.estimated_wait = Gauge(
            "irvs_estimated_wait_seconds",
            "The queue's estimated wait: queued work over the measured sampler throughput.",
            registry=self.registry,
        )

    def observe_request(self, endpoint: str, status: int, seconds: float) -> None:
        self.requests.labels(endpoint, str(status)).inc()
        self.latency.labels(endpoint, str(status)).observe(seconds)

    def render(self) -> bytes:
        return generate_latest(self.registry)
