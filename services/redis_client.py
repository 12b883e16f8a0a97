"""Opening Redis: one server, or a Redis Cluster reached through any of its nodes.

`HVWATCH_REDIS_CLUSTER=1` makes `HVWATCH_REDIS_URL` name one node of a cluster; the clients are then
redis-py's `RedisCluster`, which route every command (and every EVALSHA of a pipeline) to the node
of its key's slot, following MOVED when the slots move. The service's requests each touch one slot
(`services.keys`), which is what lets them be routed at all. The worker's one multi-stream read is
the exception it handles itself (`cluster_enabled`).
"""

from __future__ import annotations

from typing import Any

import redis
import redis.asyncio as aioredis
from redis.asyncio.cluster import RedisCluster as AsyncRedisCluster
from redis.cluster import RedisCluster

from services.settings import Settings

SyncClient = redis.Redis | RedisCluster
AsyncClient = aioredis.Redis | AsyncRedisCluster


def sync_client(settings: Settings) -> SyncClient:
    if settings.redis_cluster:
        return RedisCluster.from_url(settings.redis_url)
    return redis.Redis.from_url(settings.redis_url)


def async_client(settings: Settings, **options: Any) -> AsyncClient:
    """The API's client. A burst of requests beyond `redis_max_connections` waits for a connection
    (a blocking pool, up to `redis_pool_wait_s`): redis-py's default pool raised at once, so 300
    concurrent requests got 201 503s and /readyz said Redis was down."""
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


def info_per_server(reply: dict[str, Any], field: str) -> list[dict[str, Any]]:
    """The per-server sections of an INFO reply: the reply itself from one server (it holds `field`,
    one of the section's own fields), or each node's from a cluster client asked for several nodes
    (keyed by node)."""
    if field in reply:
        return [reply]
    return [node for node in reply.values() if isinstance(node, dict)]
