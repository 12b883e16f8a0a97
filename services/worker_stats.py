"""Worker counters and histogram buckets kept in the `hv:stats` hash (the API re-exports them)."""

from __future__ import annotations

from collections import defaultdict

import redis

from services import keys

# 5 ms apart from 25 to 50 ms, where a step's commit and its alarms land (the 30 ms due grace, then the
# work): with one 25-50 ms bucket the p50 and the p99 both read 50 ms and a drift inside it never showed
# (found by a soak test); finer up to 250 ms too, where bench-e2e reads its p99 estimate
LATENCY_BUCKETS_S = (0.001, 0.0025, 0.005, 0.01, 0.02, 0.025, 0.03, 0.035, 0.04, 0.045, 0.05, 0.06, 0.075,
                     0.1, 0.15, 0.2, 0.25, 0.5, 1.0, 2.5)
BATCH_BUCKETS = (1, 8, 32, 128, 512, 1024, 2048, 4096, 8192)


def bucket_field(name: str, value: float, buckets: tuple[float, ...]) -> str:
    for le in buckets:
        if value <= le:
            return f"{name}_le_{le:g}"
    return f"{name}_le_inf"


class Stats:
    """Accumulates in memory; `flush` adds everything to Redis in one pipeline (HINCRBYFLOAT)."""

    def __init__(self) -> None:
        self.pending: dict[str, float] = defaultdict(float)

    def add(self, name: str, value: float = 1.0) -> None:
        self.pending[name] += value

    def observe(self, name: str, value: float, buckets: tuple[float, ...]) -> None:
        self.pending[bucket_field(name, value, buckets)] += 1.0
        self.pending[f"{name}_sum"] += value

    def flush(self, client: redis.Redis) -> None:
        if not self.pending:
            return
        pipe = client.pipeline(transaction=False)
        self.queue(pipe)
        pipe.execute()

    def queue(self, pipe: redis.client.Pipeline) -> None:
        """Add the pending counts to a pipeline the caller executes (no round trip of their own)."""
        for field_name, value in self.pending.items():
            pipe.hincrbyfloat(keys.STATS, field_name, value)
        self.pending.clear()
