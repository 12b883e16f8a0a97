"""Worker counters and histogram buckets kept in the `hv:stats` hash (the API re-exports them)."""

from __future__ import annotations

from collections import defaultdict

import redis

from services import keys

LATENCY_BUCKETS_S = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.075, 0.1, 0.25, 0.5, 1.0, 2.5)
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
