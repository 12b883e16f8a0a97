"""Opening Redis: the API's pool waits for a free connection instead of failing a burst; a Redis that
writes its data to disk is found, on one server and on any node of a cluster."""

from __future__ import annotations

import asyncio
from collections.abc import Iterator
from contextlib import contextmanager

import pytest
import redis
from redis.cluster import RedisCluster

from services import redis_client
from services.settings import Settings


def test_a_burst_beyond_the_pool_waits_for_connections(redis_url: str) -> None:
    """20 concurrent blocking calls on a pool of 2 connections: all answered (redis-py's default pool
    raised MaxConnectionsError past its size, which the API turned into 503s and a false readyz)."""
    settings = Settings(redis_url=redis_url, redis_max_connections=2, redis_pool_wait_s=10)

    observer = redis.Redis.from_url(redis_url)
    before = len(observer.client_list())

    async def go() -> tuple[list, int]:
        client = redis_client.async_client(settings)
        try:  # BLPOP holds its connection for its timeout: 20 of them need 10 rounds of 2
            replies = await asyncio.gather(*[client.blpop([f"nothing-{i}"], timeout=0.05) for i in range(20)])
            return replies, len(observer.client_list()) - before
        finally:
            await client.aclose()

    replies, opened = asyncio.run(go())
    assert replies == [None] * 20 and opened <= 2


@contextmanager
def saving(client: redis.Redis, save: str = "3600 1", appendonly: str = "no") -> Iterator[None]:
    """The server configured to write its data to disk (in its --dir, a test folder), then back."""
    client.config_set("save", save)
    client.config_set("appendonly", appendonly)
    try:
        yield
    finally:
        client.config_set("appendonly", "no")
        client.config_set("save", "")


def test_a_redis_that_writes_to_disk_is_found(redis_url: str) -> None:
    """Found by a privacy review: an operator's Redis with the stock `save` wrote the raw positions
    into dump.rdb, and nothing said so (the service's own Redis runs with --save '' --appendonly no)."""
    client = redis.Redis.from_url(redis_url)
    assert redis_client.disk_persistence(client) is None
    with saving(client):
        found = redis_client.disk_persistence(client)
    assert found is not None and "RDB snapshots (save '3600 1')" in found and "--save ''" in found
    with saving(client, save="", appendonly="yes"):
        found = redis_client.disk_persistence(client)
    assert found is not None and "append-only file" in found and "RDB" not in found
    assert redis_client.disk_persistence(client) is None


def test_a_cluster_node_that_writes_to_disk_is_found(redis_cluster3_url: str) -> None:
    cluster = RedisCluster.from_url(redis_cluster3_url)
    assert redis_client.disk_persistence(cluster) is None
    last = cluster.get_nodes()[-1]  # one node of three, not the one the URL names
    with saving(redis.Redis(host=last.host, port=last.port)):
        found = redis_client.disk_persistence(cluster)
    assert found is not None and "RDB snapshots" in found


def test_a_redis_that_refuses_config_cannot_be_checked(redis_url: str) -> None:
    client = redis.Redis.from_url(redis_url)
    client.acl_setuser("no-config", enabled=True, nopass=True, commands=["+@all", "-config"], keys=["*"])
    try:
        limited = redis.Redis.from_url(redis_url, username="no-config")
        found = redis_client.disk_persistence(limited)
    finally:
        client.acl_deluser("no-config")
    assert found is not None and found.startswith("persistence could not be checked")


def test_the_clock_keeps_the_offset_of_the_quickest_round_trip(monkeypatch) -> None:
    """A TIME reply read late (the process descheduled on a loaded host) put the offset half that
    delay off, and every grace deadline with it (bench-service's p99 went from ~90 to ~150 ms); a
    clock that stepped is taken at once, not after a minute (a review of the day's features)."""
    import time as time_module

    from services.redis_client import RedisClock

    now = [1000.0]
    monkeypatch.setattr(time_module, "monotonic", lambda: now[0])
    clock = RedisClock(keep_best_s=60.0)
    clock.measured((100, 0), 100.0, 0.001)  # 1 ms round trip: Redis 0.0 ms ahead
    assert clock.offset_ms == 0.0
    clock.measured((100, 8000), 100.0, 0.020)  # a 20 ms round trip read late: 8 ms, within its error
    assert clock.offset_ms == 0.0
    clock.measured((200, 300), 200.0, 0.001)  # as quick: taken (the clocks drifted 0.3 ms)
    assert clock.offset_ms == pytest.approx(0.3)
    clock.measured((303, 0), 300.0, 0.020)  # Redis 3 s ahead now (a failover, a stepped clock): at once
    assert clock.offset_ms == 3000.0
    clock.measured((400, 0), 400.0, -0.5)  # a round trip timed negative is no better than 0 ms
    assert clock.offset_ms == 0.0  # (3 s apart again: a step, taken)
    now[0] += 61.0  # past keep_best_s, any measurement is taken
    clock.measured((500, 2000), 500.0, 0.010)
    assert clock.offset_ms == pytest.approx(2.0)
