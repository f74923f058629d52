"""Prometheus metrics of one app instance (its own registry: no process-wide globals)."""

from __future__ import annotations

from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    generate_latest,
)

STEP_BUCKETS = (1e-5, 3e-5, 1e-4, 3e-4, 1e-3, 3e-3, 1e-2, 3e-2, 0.1, 0.3, 1.0)
BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256, 512)


class Metrics:
    content_type = CONTENT_TYPE_LATEST

    def __init__(self) -> None:
        r = self.registry = CollectorRegistry()
        self.samples = Counter("evap_samples", "samples applied", ["backend", "transport"],
                               registry=r)
        self.errors = Counter("evap_errors", "errors reported to clients", ["kind", "transport"],
                              registry=r)
        self.step_seconds = Histogram("evap_step_seconds",
                                      "duration of one (batched) step call [s]", ["backend"],
                                      buckets=STEP_BUCKETS, registry=r)
        self.batch_size = Histogram("evap_batch_size", "sessions stepped in one call",
                                    ["backend"], buckets=BATCH_BUCKETS, registry=r)
        self.sessions = Gauge("evap_active_sessions", "open sessions", ["backend"], registry=r)
        self.gaps = Counter("evap_sample_gaps", "gaps in the samples' source times t (more "
                            "than 1.5 periods)", ["transport"], registry=r)
        self.evicted = Counter("evap_sessions_evicted", "sessions evicted when idle", registry=r)
        self.zenoh_received = Counter("evap_zenoh_received", "Zenoh sample messages received",
                                      registry=r)
        self.zenoh_dropped = Counter("evap_zenoh_dropped",
                                     "Zenoh messages dropped (malformed, refused, failed)",
                                     ["reason"], registry=r)
        self.zenoh_foreign = Counter(
            "evap_zenoh_foreign", "replicas: Zenoh samples of sessions another replica owns "
            "(kept in the ring of foreign samples, not applied here)", registry=r)
        self.cluster_fenced = Counter(
            "evap_cluster_fenced", "replicas: sessions whose snapshot the state store refused "
            "(another replica took them over)", registry=r)
        self.cluster_two_owners = Counter(
            "evap_cluster_two_owners", "replicas: times a session was seen with two owner "
            "tokens", registry=r)
        self.cluster_handoffs = Counter(
            "evap_cluster_handoffs", "replicas: sessions handed over or taken over",
            ["direction"], registry=r)
        self.cluster_forwarded = Counter(
            "evap_cluster_forwarded", "replicas: HTTP requests forwarded to their session's "
            "owner", registry=r)
        self.cluster_replayed = Counter(
            "evap_cluster_replayed", "replicas: kept foreign samples applied after a take-over",
            registry=r)
        self.zenoh_published = Counter("evap_zenoh_published", "Zenoh messages published",
                                       ["topic"], registry=r)
        self.outside_support = Counter(
            "evap_outside_support", "estimates whose input lay outside the model's support",
            ["backend"], registry=r)
        self.event_readers = Gauge("evap_event_readers", "open /sessions/{id}/events streams",
                                   registry=r)
        self.events_dropped = Counter(
            "evap_events_dropped", "server-sent events dropped: a reader's queue was full",
            registry=r)

        self.snapshot_failures = Counter(
            "evap_snapshot_failures", "snapshot writes that failed (retried next period)",
            registry=r)
        self.snapshot_sessions = Counter("evap_snapshot_sessions", "session records written",
                                         registry=r)
        self.snapshot_seconds = Histogram(
            "evap_snapshot_seconds", "one snapshot round, copy and write [s]",
            buckets=(1e-3, 3e-3, 1e-2, 3e-2, 0.1, 0.3, 1.0, 3.0, 10.0), registry=r)
        self.snapshot_copy_seconds = Histogram(
            "evap_snapshot_copy_seconds", "the event loop's share of a snapshot round [s]",
            buckets=(1e-4, 3e-4, 1e-3, 3e-3, 1e-2, 3e-2, 0.1, 0.3, 1.0), registry=r)
        self.restored = Counter("evap_sessions_restored", "sessions restored from the state "
                                "store at start", ["clean"], registry=r)
        self.model_swaps = Counter("evap_model_swaps", "model swaps", ["outcome"], registry=r)

    def render(self) -> bytes:
        return generate_latest(self.registry)
