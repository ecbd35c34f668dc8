"""Prometheus metrics of one service instance, on its own registry (so several apps in one process, as in tests,
do not collide). Everything a model version does is labelled by `model` and `version`; requests by endpoint
and status, and by the model and version that answered them where one did ("" otherwise)."""

from __future__ import annotations

import contextlib

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest

# Latency buckets from sub-millisecond (explicit models) to seconds (big Langevin batches).
LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)
BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024)
VERSION_LABELS = ("model", "version")


class ServiceMetrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter(
            "irvs_requests_total",
            "Requests answered, by endpoint (route template or zenoh channel), status code (499: the client "
            "closed the connection before its answer), and the model and version that answered.",
            ["endpoint", "status", *VERSION_LABELS],
            registry=self.registry,
        )
        self.latency = Histogram(
            "irvs_request_seconds",
            "Time from arrival to answer, by endpoint, status code, model and version.",
            ["endpoint", "status", *VERSION_LABELS],
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.batch_rows = Histogram(
            "irvs_batch_rows",
            "Observation rows per sampler call (merged across requests).",
            VERSION_LABELS,
            buckets=BATCH_BUCKETS,
            registry=self.registry,
        )
        self.batch_requests = Histogram(
            "irvs_batch_requests",
            "Requests merged into one sampler call.",
            VERSION_LABELS,
            buckets=BATCH_BUCKETS,
            registry=self.registry,
        )
        self.queue_depth = Gauge(
            "irvs_queue_depth", "Requests waiting for the sampler.", VERSION_LABELS, registry=self.registry
        )
        self.sampler_seconds = Histogram(
            "irvs_sampler_seconds",
            "Duration of one sampler call.",
            VERSION_LABELS,
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.rejected = Counter(
            "irvs_rejected_total",
            "Requests refused at once, by reason (queue_full, draining, deadline: the estimated wait exceeds it, work: over a per-request budget, queued_work: the queue holds --max-queued-work-s of work).",
            [*VERSION_LABELS, "reason"],
            registry=self.registry,
        )
        self.dropped = Counter(
            "irvs_dropped_total",
            "Accepted requests answered without being served, by reason (client_gone, deadline, drain).",
            [*VERSION_LABELS, "reason"],
            registry=self.registry,
        )
        self.estimated_wait = Gauge(
            "irvs_estimated_wait_seconds",
            "The queue's estimated wait: queued work over the measured sampler throughput.",
            VERSION_LABELS,
            registry=self.registry,
        )

    def observe_request(
        self, endpoint: str, status: int, seconds: float, model: str = "", version: int | str = ""
    ) -> None:
        labels = (endpoint, str(status), model, str(version))
        self.requests.labels(*labels).inc()
        self.latency.labels(*labels).observe(seconds)

    def version(self, model: str, version: int) -> VersionMetrics:
        return VersionMetrics(self, model, version)

    def render(self) -> bytes:
        return generate_latest(self.registry)


class _Reasons:
    """A counter by reason, for one model version."""

    def __init__(self, counter: Counter, model: str, version: str) -> None:
        self._counter, self._model, self._version = counter, model, version

    def labels(self, reason: str) -> Counter:
        return self._counter.labels(self._model, self._version, reason)


class VersionMetrics:
    """The metrics of one loaded model version: what its batcher and request edge write."""

    def __init__(self, metrics: ServiceMetrics, model: str, version: int) -> None:
        labels = (model, str(version))
        self.service = metrics
        self.model, self.version = model, version
        self.batch_rows = metrics.batch_rows.labels(*labels)
        self.batch_requests = metrics.batch_requests.labels(*labels)
        self.queue_depth = metrics.queue_depth.labels(*labels)
        self.sampler_seconds = metrics.sampler_seconds.labels(*labels)
        self.estimated_wait = metrics.estimated_wait.labels(*labels)
        self.rejected = _Reasons(metrics.rejected, *labels)
        self.dropped = _Reasons(metrics.dropped, *labels)

    def observe_request(self, endpoint: str, status: int, seconds: float) -> None:
        self.service.observe_request(endpoint, status, seconds, self.model, self.version)

    def render(self) -> bytes:
        return self.service.render()

    def retire(self) -> None:
        """Forget the gauges of a version no longer served (its counters stay: they are its history)."""
        for gauge in (self.service.queue_depth, self.service.estimated_wait):
            with contextlib.suppress(KeyError):  # never set
                gauge.remove(self.model, str(self.version))
