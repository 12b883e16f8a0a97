"""Opening Redis: one server, or a Redis Cluster reached through any of its nodes.

`HVWATCH_REDIS_CLUSTER=1` makes `HVWATCH_REDIS_URL` name one node of a cluster; the clients are then
redis-py's `RedisCluster`, which route every command (and every EVALSHA of a pipeline) to the node
of its key's slot, following MOVED when the slots move. The service's requests each touch one slot
(`services.keys`), which is what lets them be routed at all. The worker's one multi-stream read is
the exception it handles itself (`cluster_enabled`).
"""

from __future__ import annotations

import math
import time
from typing import Any

import redis
import redis.asyncio as aioredis
from redis.asyncio.cluster import RedisCluster as AsyncRedisCluster
from redis.cluster import RedisCluster

from services.settings import Settings

SyncClient = redis.Redis | RedisCluster
AsyncClient = aioredis.Redis | AsyncRedisCluster


def sync_client(settings: Settings) -> SyncClient:
    """The worker's client. Every command fails after `redis_timeout_s` unanswered (as all clients
    here): without a socket timeout a hung node (SIGSTOPped, a stalled VM) held every command for as
    long as it hung, where a dead one fails at once (review, session 20)."""
    if settings.redis_cluster:
        return RedisCluster.from_url(settings.redis_url, socket_timeout=settings.redis_timeout_s)
    return redis.Redis.from_url(settings.redis_url, socket_timeout=settings.redis_timeout_s)


def async_client(settings: Settings, **options: Any) -> AsyncClient:
    """The API's client. A burst of requests beyond `redis_max_connections` waits for a connection
    (a blocking pool, up to `redis_pool_wait_s`): redis-py's default pool raised at once, so 300
    concurrent requests got 201 503s and /readyz said Redis was down."""
    options.setdefault("socket_timeout", settings.redis_timeout_s)
    if settings.redis_cluster:
        return AsyncRedisCluster.from_url(settings.redis_url, max_connections=settings.redis_max_connections,
                                          **options)
    pool = aioredis.BlockingConnectionPool.from_url(
        settings.redis_url, max_connections=settings.redis_max_connections,
        timeout=settings.redis_pool_wait_s, **options)
    return aioredis.Redis.from_pool(pool)  # owns the pool: aclose() closes its connections


def cluster_enabled(client: SyncClient) -> bool:
    """Whether the server runs in cluster mode, where a request must keep its keys in one slot (a
    cluster client, or a plain one talking to a one-node cluster)."""
    if isinstance(client, RedisCluster):
        return True
    return bool(int(client.info("cluster").get("cluster_enabled", 0)))


def time_reply_ms(reply: Any) -> float:
    """A TIME reply as ms since the epoch (a cluster client's reply is keyed by node: any one). Redis's
    clock is the one the service keeps time by (arrivals, heartbeats, alarm ids)."""
    if isinstance(reply, dict):
        reply = next(iter(reply.values()))
    seconds, micros = reply
    return int(seconds) * 1000.0 + int(micros) / 1000.0


class RedisClock:
    """Redis's clock as this host reads it: its own clock plus the offset to Redis's TIME, measured
    with half a round trip of error (`measured`) and re-measured every `every_s` (`due`), so that a
    timestamp costs no round trip and is taken when the event happens (an arrival at the API, not
    when its script runs a batch's planning later).

    The offset kept is that of the quickest round trip of the last `keep_best_s` (as NTP does): on
    a loaded host a reply read late (the process descheduled for 20 ms) would put the offset 10 ms
    off, and every grace deadline with it until the next measurement. A measurement that disagrees
    with the kept offset by more than both their error bounds is a clock that stepped (NTP, a
    failover to another Redis host), taken at once. Round trips are timed on the monotonic clock."""

    def __init__(self, every_s: float = 10.0, wall_s: Any = time.time, keep_best_s: float = 60.0) -> None:
        self.every_s = every_s
        self.keep_best_s = keep_best_s
        self.wall_s = wall_s  # this host's clock (seconds); tests replace it
        self.offset_ms = 0.0
        self._measured_at: float | None = None  # monotonic
        self._best_rtt_ms = math.inf
        self._best_at = -math.inf  # monotonic

    def due(self) -> bool:
        return self._measured_at is None or time.monotonic() - self._measured_at >= self.every_s

    def measured(self, reply: Any, wall_s: float, rtt_s: float) -> None:
        """Take a TIME reply read at this host's `wall_s` (the midpoint) over a round trip of `rtt_s`
        (monotonic)."""
        now = time.monotonic()
        rtt_ms = max(0.0, rtt_s * 1000.0)
        offset_ms = time_reply_ms(reply) - wall_s * 1000.0
        stepped = abs(offset_ms - self.offset_ms) > (rtt_ms + self._best_rtt_ms) / 2.0
        if rtt_ms <= self._best_rtt_ms or stepped or now - self._best_at > self.keep_best_s:
            self.offset_ms = offset_ms
            self._best_rtt_ms, self._best_at = rtt_ms, now
        self._measured_at = now

    def now_ms(self, wall_s: float | None = None) -> int:
        """Redis's clock now, or at this host's `wall_s` (ms since the epoch)."""
        return int((self.wall_s() if wall_s is None else wall_s) * 1000.0 + self.offset_ms)

    def sync(self, client: SyncClient) -> None:
        started = time.monotonic()
        reply = client.time()
        rtt_s = time.monotonic() - started
        self.measured(reply, self.wall_s() - rtt_s / 2.0, rtt_s)

    async def sync_async(self, client: AsyncClient) -> None:
        started = time.monotonic()
        reply = await client.time()
        rtt_s = time.monotonic() - started
        self.measured(reply, self.wall_s() - rtt_s / 2.0, rtt_s)


async def time_ms(client: AsyncClient, **options: Any) -> int:
    """Redis's clock (ms; `options` such as target_nodes go to TIME). Never in a pipeline: a cluster
    pipeline refuses keyless commands."""
    return int(time_reply_ms(await client.time(**options)))


def info_per_server(reply: dict[str, Any], field: str) -> list[dict[str, Any]]:
    """The per-server parts of an INFO (or CONFIG GET) reply: the reply itself from one server (it
    holds `field`, one of the section's own fields or the parameter asked for), or each node's from a
    cluster client asked for several nodes (keyed by node)."""
    if field in reply:
        return [reply]
    return [node for node in reply.values() if isinstance(node, dict)]


FIX_PERSISTENCE = "run it with --save '' --appendonly no (README: Privacy by design)"


def disk_persistence(client: SyncClient) -> str | None:
    """What is wrong with the server's persistence for this service, as the rest of a log line after
    "redis ", or None: it (or any node of a cluster) writes its data to disk, by RDB snapshots
    (`save`) or an append-only file, where raw positions outlive their TTLs until the file is
    rewritten. The service's own Redis runs without either (privacy by design); an operator's is
    checked, not changed. A server that refuses CONFIG (a managed Redis may rename it) cannot be
    checked, which is said too."""
    try:
        if isinstance(client, RedisCluster):
            replies = [client.config_get(name, target_nodes=RedisCluster.ALL_NODES)
                       for name in ("save", "appendonly")]
        else:
            replies = [client.config_get(name) for name in ("save", "appendonly")]
    except redis.ResponseError as exc:
        return f"persistence could not be checked (CONFIG GET refused: {exc}): {FIX_PERSISTENCE}"
    found: set[str] = set()
    for name, reply in zip(("save", "appendonly"), replies, strict=True):
        for node in info_per_server(reply, name):
            value = str(node.get(name) or "")
            if name == "save" and value.strip():
                found.add(f"RDB snapshots (save {value!r})")
            if name == "appendonly" and value == "yes":
                found.add("an append-only file (appendonly yes)")
    if not found:
        return None
    return (f"writes its data to disk, {' and '.join(sorted(found))}: the raw positions then outlive "
            f"their TTLs in its files until they are rewritten; {FIX_PERSISTENCE}")
