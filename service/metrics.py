"""Prometheus metrics of one app (its own CollectorRegistry: no process-global state, so
two apps in one process, as in tests, never share counters)."""

from __future__ import annotations

from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Gauge, Histogram, generate_latest

LATENCY_BUCKETS = (0.005, 0.01, 0.02, 0.03, 0.05, 0.075, 0.1, 0.15, 0.2, 0.3, 0.5, 0.75, 1.0, 2.0, 5.0, 10.0)
BATCH_BUCKETS = (1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 64)


class Metrics:
    """requests by route and status, latency by route, batch sizes, queue depth, and the
    active bundle (a gauge at 1 labelled with its id)."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter("s2dhand_requests", "HTTP requests by route template, method and status",
                                ["route", "method", "status"], registry=self.registry)
        self.latency = Histogram("s2dhand_request_seconds", "HTTP request latency by route template",
                                 ["route"], buckets=LATENCY_BUCKETS, registry=self.registry)
        self.batch_size = Histogram("s2dhand_batch_size", "pairs per engine call",
                                    buckets=BATCH_BUCKETS, registry=self.registry)
        self.queue_depth = Gauge("s2dhand_queue_depth", "pairs waiting for a batch", registry=self.registry)
        self.active_bundle = Gauge("s2dhand_active_bundle", "1 for the bundle serving requests",
                                   ["bundle_id"], registry=self.registry)
        self.swaps = Counter("s2dhand_bundle_swaps", "activations and rollbacks that took effect",
                             registry=self.registry)

    def set_active(self, bundle_id: str | None) -> None:
        self.active_bundle.clear()
        if bundle_id is not None:
            self.active_bundle.labels(bundle_id=bundle_id).set(1)

    def render(self) -> tuple[bytes, str]:
        return generate_latest(self.registry), CONTENT_TYPE_LATEST
