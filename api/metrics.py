"""Prometheus metrics of the API process, plus the workers' figures read from Redis at scrape time.

The API counts what it sees itself (ingest requests, messages, observations, subscribers, alarms
sent). Workers are separate processes: they add their counters and histogram buckets to the
`hv:stats` hash (`services.worker.Stats`), and `/metrics` re-exports them together with the due
streams' lag and pending counts, so one scrape of the API shows the whole service.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily

from services.worker_stats import BATCH_BUCKETS, LATENCY_BUCKETS_S


class ApiMetrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        self.requests = Counter(
            "hvwatch_ingest_requests",
            "share requests by endpoint and status code",
            ["endpoint", "code"],
            registry=r,
        )
        self.messages = Counter(
            "hvwatch_ingest_messages", "share messages by outcome", ["status"], registry=r
        )
        self.observations = Counter("hvwatch_ingest_observations", "positions stored", registry=r)
        self.late_samples = Counter(
            "hvwatch_ingest_late_samples", "samples stored on a step its region had already detected "
            "(history only: that step's detection is not redone)", registry=r)
        self.ingest_seconds = Histogram(
            "hvwatch_ingest_seconds",
            "time to validate and store a request",
            buckets=LATENCY_BUCKETS_S,
            registry=r,
        )
        self.subscribers = Gauge("hvwatch_ws_subscribers", "open alarm subscriptions", registry=r)
        self.alarms_sent = Counter("hvwatch_ws_alarms_sent", "alarm frames sent to subscribers", registry=r)
        self.slow_closed = Counter(
            "hvwatch_ws_slow_closed", "subscribers closed for falling behind", registry=r
        )
        self.ws_refused = Counter(
            "hvwatch_ws_refused", "subscriptions refused or ended by the service, by reason (no_token, "
            "query_token: HVWATCH_WS_QUERY_TOKEN=0, bad_token, bad_filter, full: HVWATCH_WS_MAX_SUBSCRIBERS, "
            "unavailable: the alarm stream)",
            ["reason"], registry=r)
        self.hub_read_errors = Counter(
            "hvwatch_ws_hub_read_errors", "failed reads of the alarm stream by the fan-out (retried)",
            registry=r)
        self.redis_up = Gauge(
            "hvwatch_redis_up", "1 when the last scrape read the workers' figures from Redis, else 0 (Redis "
            "down or not answering within 2 s: the worker and stream series are then absent)", registry=r)
        self.redis_view = RedisView()
        r.register(self.redis_view)


class RedisView:
    """A collector over the latest snapshot of Redis-held figures (filled in by the /metrics handler)."""

    def __init__(self) -> None:
        self.snapshot: dict[str, Any] = {}

    def collect(self) -> Iterator[Any]:
        snap = self.snapshot
        if not snap:
            return
        lag = GaugeMetricFamily(
            "hvwatch_stream_lag", "due entries not yet delivered to a worker (all of a stream no worker has "
            "read yet: no consumer group)", labels=["partition"]
        )
        pending = GaugeMetricFamily(
            "hvwatch_stream_pending", "due entries delivered, not yet acknowledged", labels=["partition"]
        )
        oldest = GaugeMetricFamily(
            "hvwatch_stream_oldest_age_seconds",
            "how long ago the oldest due entry not yet acknowledged arrived (0: none): the workers' lag, "
            "in time",
            labels=["partition"],
        )
        for partition, (lag_n, pending_n) in sorted(snap.get("streams", {}).items()):
            lag.add_metric([str(partition)], lag_n)
            pending.add_metric([str(partition)], pending_n)
        for partition, age_s in sorted(snap.get("oldest_age_s", {}).items()):
            oldest.add_metric([str(partition)], age_s)
        yield lag
        yield pending
        yield oldest
        yield GaugeMetricFamily(
            "hvwatch_redis_full", "1 when Redis (a node of a cluster) is over its maxmemory and refuses "
            "writes", value=float(snap.get("redis_full", False)))
        yield GaugeMetricFamily(
            "hvwatch_alarm_stream_length",
            "alarms retained in the capped stream",
            value=snap.get("alarm_stream_length", 0),
        )
        yield GaugeMetricFamily(
            "hvwatch_workers_alive", "workers with a fresh heartbeat", value=snap.get("workers_alive", 0)
        )
        stats: dict[str, float] = snap.get("stats", {})
        for name, help_text in (
            ("batches", "micro-batches processed"),
            ("region_steps", "region steps processed"),
            ("targets_predicted", "target predictions made"),
            ("errors_counted", "prediction errors fed to the detector"),
            ("errors_implausible", "prediction errors not scored: the target moved faster than any vehicle "
             "(a glitch, e.g. a GPS jump)"),
            ("alarms", "alarms published"),
            ("alarms_in_episode", "alarms counted but not published: within HVWATCH_ALARM_EPISODE_GAP_S of "
             "the target's previous one"),
            ("reclaimed", "pending entries taken over with XAUTOCLAIM"),
            ("late_steps", "due steps skipped because already committed"),
            ("held_steps", "due steps held back for a halo neighbour behind them (a crossing target)"),
            ("shed_steps", "due steps committed undetected, later than HVWATCH_WORKER_MAX_LAG_S"),
            ("expired_steps", "due steps detected after their raw observations expired (seen empty)"),
            ("states_restarted", "region states summed under another calibration, restarted at zero"),
            ("states_unreadable", "region states that did not decode (corrupt, foreign), restarted at zero"),
            ("blobs_unreadable", "track or prediction blobs that did not decode, read as absent"),
            ("foreign_layout_entries", "due entries an API of another layout wrote, skipped "
             "(services.deployment)"),
        ):
            yield CounterMetricFamily(f"hvwatch_worker_{name}", help_text, value=stats.get(name, 0.0))
        for name, help_text, buckets in (
            ("batch_targets", "targets per inference batch", BATCH_BUCKETS),
            ("batch_seconds", "time to process one micro-batch of due steps", LATENCY_BUCKETS_S),
            ("inference_seconds", "ONNX inference time per batch", LATENCY_BUCKETS_S),
            ("obs_to_alarm_seconds", "first observation of a step to its alarm", LATENCY_BUCKETS_S),
            (
                "obs_to_commit_seconds",
                "first observation of a step to its detector commit",
                LATENCY_BUCKETS_S,
            ),
        ):
            cumulative = []
            running = 0.0
            for le in buckets:
                running += stats.get(f"{name}_le_{le:g}", 0.0)
                cumulative.append((f"{le:g}", running))
            running += stats.get(f"{name}_le_inf", 0.0)
            cumulative.append(("+Inf", running))
            yield HistogramMetricFamily(
                f"hvwatch_worker_{name}",
                help_text,
                buckets=cumulative,
                sum_value=stats.get(f"{name}_sum", 0.0),
            )
