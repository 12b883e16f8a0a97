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
    if settings.redis_cluster:
        return AsyncRedisCluster.from_url(settings.redis_url, **options)
    return aioredis.Redis.from_url(settings.redis_url, **options)


def cluster_enabled(client: SyncClient) -> bool:
    """Whether the server runs in cluster mode, where a request must keep its keys in one slot (a
    cluster client, or a plain one talking to a one-node cluster)."""
    if isinstance(client, RedisCluster):
        return True
    return bool(int(client.info("cluster").get("cluster_enabled", 0)))
