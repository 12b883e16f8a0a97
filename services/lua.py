"""Lua scripts run in pipelines by EVALSHA, without a round trip to check that they are loaded.

redis-py's `Script` objects, queued on a pipeline, make every `execute()` send `SCRIPT EXISTS` and
wait for its reply before the pipeline itself: one more round trip per ingest request and per
worker commit (measured with py-spy under bench-e2e load: 4-5 % of the API's and of the worker's
time). Here a pipeline of script calls is sent as plain EVALSHAs; a call answered NOSCRIPT (a
restarted or flushed Redis) did not run, so the script is loaded and exactly those calls are sent
again. Every other call ran once: nothing is applied twice.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import redis
import redis.asyncio as aioredis
from redis.exceptions import NoScriptError

ATTEMPTS = 3  # a script flushed again between loading it and the retry: try once more, then give up


@dataclass(frozen=True)
class LuaScript:
    source: str
    sha: str = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "sha", hashlib.sha1(self.source.encode()).hexdigest())


@dataclass(frozen=True)
class ScriptCall:
    script: LuaScript
    keys: Sequence[str]
    args: Sequence[Any]


def _queue(pipe: Any, calls: list[ScriptCall], todo: list[int]) -> None:
    for i in todo:
        c = calls[i]
        pipe.evalsha(c.script.sha, len(c.keys), *c.keys, *c.args)


def _sort(replies: list[Any], todo: list[int], results: list[Any]) -> list[int]:
    """Store the replies of `todo` into `results`; return the calls answered NOSCRIPT."""
    missing = []
    for i, reply in zip(todo, replies, strict=True):
        if isinstance(reply, NoScriptError):
            missing.append(i)
        elif isinstance(reply, Exception):
            raise reply
        else:
            results[i] = reply
    return missing


def run_scripts(client: redis.Redis, calls: list[ScriptCall]) -> list[Any]:
    """The reply of every call, in order, sent as one pipeline (not a transaction)."""
    results: list[Any] = [None] * len(calls)
    todo = list(range(len(calls)))
    for _ in range(ATTEMPTS):
        if not todo:
            break
        pipe = client.pipeline(transaction=False)
        _queue(pipe, calls, todo)
        todo = _sort(pipe.execute(raise_on_error=False), todo, results)
        for script in {calls[i].script for i in todo}:
            client.script_load(script.source)
    if todo:
        raise NoScriptError(f"{len(todo)} script calls still answered NOSCRIPT after loading")
    return results


async def run_scripts_async(client: aioredis.Redis, calls: list[ScriptCall]) -> list[Any]:
    """`run_scripts` on an asyncio client."""
    results: list[Any] = [None] * len(calls)
    todo = list(range(len(calls)))
    for _ in range(ATTEMPTS):
        if not todo:
            break
        pipe = client.pipeline(transaction=False)
        _queue(pipe, calls, todo)
        todo = _sort(await pipe.execute(raise_on_error=False), todo, results)
        for script in {calls[i].script for i in todo}:
            await client.script_load(script.source)
    if todo:
        raise NoScriptError(f"{len(todo)} script calls still answered NOSCRIPT after loading")
    return results
