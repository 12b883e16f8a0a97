"""Opening Redis: the API's pool waits for a free connection instead of failing a burst."""

from __future__ import annotations

import asyncio

import redis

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
