"""Script pipelines (`services.lua`) on a real Redis: no SCRIPT EXISTS, exactly once after a flush."""

from __future__ import annotations

import asyncio

import pytest
import redis
import redis.asyncio as aioredis

from services.lua import LuaScript, ScriptCall, run_scripts, run_scripts_async

COUNT = LuaScript("return redis.call('INCRBY', KEYS[1], ARGV[1])")
FAIL = LuaScript("return redis.error_reply('refused by the script')")


def commands_seen(client: redis.Redis, action) -> list[str]:
    """The commands Redis ran for `action()`, by command statistics."""
    client.config_resetstat()
    action()
    return sorted(k.removeprefix("cmdstat_") for k in client.info("commandstats"))


def test_calls_run_once_each_in_order_without_script_exists(redis_url: str) -> None:
    client = redis.Redis.from_url(redis_url)
    client.script_load(COUNT.source)
    calls = [ScriptCall(COUNT, ["a"], [1]), ScriptCall(COUNT, ["b"], [5]), ScriptCall(COUNT, ["a"], [2])]
    seen = commands_seen(client, lambda: run_scripts(client, calls))
    assert int(client.get("a")) == 3 and int(client.get("b")) == 5
    assert "evalsha" in seen and "script|exists" not in seen and "script|load" not in seen
    assert run_scripts(client, calls) == [4, 10, 6]


def test_a_flushed_script_is_loaded_and_each_call_still_applied_once(redis_url: str) -> None:
    client = redis.Redis.from_url(redis_url)
    client.script_flush()
    calls = [ScriptCall(COUNT, ["a"], [1]), ScriptCall(COUNT, ["a"], [10])]
    assert run_scripts(client, calls) == [1, 11]
    assert int(client.get("a")) == 11  # NOSCRIPT calls did not run: resent once, applied once
    assert client.script_exists(COUNT.sha) == [True]


def test_other_errors_are_raised(redis_url: str) -> None:
    client = redis.Redis.from_url(redis_url)
    with pytest.raises(redis.ResponseError, match="refused by the script"):
        run_scripts(client, [ScriptCall(COUNT, ["a"], [1]), ScriptCall(FAIL, [], [])])


def test_async_runner_matches(redis_url: str) -> None:
    async def go() -> list:
        client = aioredis.Redis.from_url(redis_url)
        try:
            await client.script_flush()
            calls = [ScriptCall(COUNT, ["x"], [2]), ScriptCall(COUNT, ["x"], [3])]
            return await run_scripts_async(client, calls)
        finally:
            await client.aclose()

    assert asyncio.run(go()) == [2, 5]
    assert int(redis.Redis.from_url(redis_url).get("x")) == 5
