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

from redis.exceptions import NoScriptError

from services.redis_client import AsyncClient, SyncClient

ATTEMPTS = 3  # a script flushed again between loading it and the retry: try once more, then give up

# A Lua prelude for scripts that trim streams by age: the server's clock in ms, the clock its stream
# ids ('*') are made of, so a MINID cut never depends on the client's clock.
SERVER_MS_LUA = """
local function server_ms()
  local now = redis.call('TIME')
  return tonumber(now[1]) * 1000 + math.floor(tonumber(now[2]) / 1000)
end
"""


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


class _Rounds:
    """The rounds of one `run_scripts`: which calls to send next, their replies so far, and which
    scripts to load before the next round (the logic both runners share; only their I/O differs)."""

    def __init__(self, calls: list[ScriptCall]) -> None:
        self.calls = calls
        self.results: list[Any] = [None] * len(calls)
        self.todo = list(range(len(calls)))
        self.rounds = 0

    def queue(self, pipe: Any) -> None:
        for i in self.todo:
            c = self.calls[i]
            pipe.evalsha(c.script.sha, len(c.keys), *c.keys, *c.args)
        self.rounds += 1

    def take(self, replies: list[Any]) -> set[LuaScript]:
        """Store the replies; return the scripts to load before resending the NOSCRIPT calls."""
        missing = []
        for i, reply in zip(self.todo, replies, strict=True):
            if isinstance(reply, NoScriptError):
                missing.append(i)
            elif isinstance(reply, Exception):
                raise reply
            else:
                self.results[i] = reply
        self.todo = missing
        if missing and self.rounds >= ATTEMPTS:
            raise NoScriptError(f"{len(missing)} script calls still answered NOSCRIPT after loading")
        return {self.calls[i].script for i in missing}


def run_scripts(client: SyncClient, calls: list[ScriptCall]) -> list[Any]:
    """The reply of every call, in order, sent as one pipeline (not a transaction)."""
    rounds = _Rounds(calls)
    while rounds.todo:
        pipe = client.pipeline(transaction=False)
        rounds.queue(pipe)
        for script in rounds.take(pipe.execute(raise_on_error=False)):
            client.script_load(script.source)
    return rounds.results


async def run_scripts_async(client: AsyncClient, calls: list[ScriptCall]) -> list[Any]:
    """`run_scripts` on an asyncio client."""
    rounds = _Rounds(calls)
    while rounds.todo:
        pipe = client.pipeline(transaction=False)
        rounds.queue(pipe)
        for script in rounds.take(await pipe.execute(raise_on_error=False)):
            await client.script_load(script.source)
    return rounds.results
