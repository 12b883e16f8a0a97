"""Ingestion: validated CAV messages -> raw observation windows in Redis, and due work for the workers.

Pure part (`check_limits`, `plan_messages`): the settings-dependent checks (422 reasons) and the
mapping of each message onto the store: every position (the CAV's own fix and each sensed object,
after association) goes to the region tile that holds it (`services.keys.region_of`) and to the
global 10 Hz step `round(t * 10)` (half up); the rows of one (message, region, step) form one chunk
`orjson([cav_id, [vehicle ids], [lon], [lat], [own 0/1]])`. Positions stay WGS84 in the store; the
worker converts them to the local metric frame of the region it processes (`services.geo`).

Store (`ShareStore.apply`): one Lua script call per partition touched (one slot: every key carries
the partition's hash tag), atomic per partition. For each message, in order:

1. `SET hv:{p}:seen:<cav>:<seq> NX PX replay_ttl`: if the guard exists the message was applied to
   this partition before -> nothing more (acknowledged as a duplicate, never applied twice).
2. else RPUSH each chunk on `hv:{p}:obs:<region>:<step>` (TTL `obs_ttl_s`), and for each region
   step seen for the first time (`SET NX` of its mark) XADD `{r, s, ms}` to the due stream.

Because the guard and the data are written in one script, a message is applied to a partition
exactly once or not at all; validation happens before any write, so nothing of a rejected message
is stored. A message whose positions span two partitions (a region border) is applied per
partition; a crash between the two calls leaves the retry to apply only the missing part.
Fusion additionally keeps only a CAV's latest report of a vehicle per step (`services.fusion`).

When is a step due? Observations of step n arrive from many CAVs in separate requests. The due
entry carries the server time the step's first observation arrived; the worker treats the step as
due `due_grace_ms` after that, or at once when an entry for a later step of the same region arrives
(see `services.worker`). Later observations of a step already processed still join the history used
by later predictions, but the step's detector update is not redone.
"""

from __future__ import annotations

import math
import time
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Any

import orjson
import redis.asyncio as aioredis

from api.schemas import ShareAck, ShareMessage
from services import keys
from services.association import target_ids
from services.settings import Settings

INGEST_LUA = """
local now_ms, obs_ttl, replay_ttl, maxlen = ARGV[1], ARGV[2], ARGV[3], ARGV[4]
local n_msg = tonumber(ARGV[5])
local k, a = 2, 6
local out = {}
local pushes = {}
local order = {}
local marked = {}
for m = 1, n_msg do
  local n_chunks = tonumber(ARGV[a]); a = a + 1
  if redis.call('SET', KEYS[k], '1', 'NX', 'PX', replay_ttl) then
    for c = 1, n_chunks do
      local obs_key, mark_key = KEYS[k + 1], KEYS[k + 2]
      local list = pushes[obs_key]
      if not list then list = {}; pushes[obs_key] = list; order[#order + 1] = obs_key end
      list[#list + 1] = ARGV[a + 2]
      if not marked[mark_key] then
        marked[mark_key] = true
        if redis.call('SET', mark_key, now_ms, 'NX', 'PX', obs_ttl) then
          redis.call('XADD', KEYS[1], 'MAXLEN', '~', maxlen, '*',
                     'r', ARGV[a], 's', ARGV[a + 1], 'ms', now_ms)
        end
      end
      k = k + 2; a = a + 3
    end
    out[m] = 1
  else
    k = k + 2 * n_chunks; a = a + 3 * n_chunks
    out[m] = 0
  end
  k = k + 1
end
for _, obs_key in ipairs(order) do
  local list = pushes[obs_key]
  for i = 1, #list, 500 do
    redis.call('RPUSH', obs_key, unpack(list, i, math.min(i + 499, #list)))
  end
  redis.call('PEXPIRE', obs_key, obs_ttl)
end
return out
"""

DUE_STREAM_MAXLEN = 1_000_000


def step_of(t_s: float) -> int:
    """The global 10 Hz grid: round(t * 10), half up."""
    return math.floor(t_s * 10.0 + 0.5)


def _error(loc: tuple[Any, ...], msg: str, value: Any = None) -> dict[str, Any]:
    return {"type": "value_error", "loc": loc, "msg": msg, "input": value}


def check_limits(
    messages: list[ShareMessage],
    settings: Settings,
    now_s: float,
    loc_prefix: tuple[Any, ...] = ("body",),
    indexed: bool = False,
) -> list[dict[str, Any]]:
    """The settings-dependent 422 reasons (clock skew, objects per sample, past samples), [] if none.

    `loc` of each reason: `loc_prefix` (+ the message's index when `indexed`) + the field.
    """
    errors: list[dict[str, Any]] = []
    skew = settings.max_clock_skew_s
    for i, msg in enumerate(messages):
        loc = (*loc_prefix, i) if indexed else loc_prefix
        if skew > 0 and abs(msg.t - now_s) > skew:
            errors.append(
                _error(
                    (*loc, "t"),
                    f"t is {msg.t - now_s:+.1f} s from the server clock (limit +-{skew:g} s)",
                    msg.t,
                )
            )
        if len(msg.sensed) > settings.max_objects:
            errors.append(
                _error(
                    (*loc, "sensed"),
                    f"{len(msg.sensed)} sensed objects, at most {settings.max_objects} allowed",
                    len(msg.sensed),
                )
            )
        if len(msg.past) > settings.max_past_samples:
            errors.append(
                _error(
                    (*loc, "past"),
                    f"{len(msg.past)} past samples, at most {settings.max_past_samples} allowed",
                    len(msg.past),
                )
            )
        for j, past in enumerate(msg.past):
            if len(past.sensed) > settings.max_objects:
                errors.append(
                    _error(
                        (*loc, "past", j, "sensed"),
                        f"{len(past.sensed)} sensed objects, at most {settings.max_objects} allowed",
                        len(past.sensed),
                    )
                )
    return errors


@dataclass
class MessagePlan:
    """One message's chunks in one partition: (region, step, chunk bytes)."""

    index: int
    cav_id: str
    seq: int
    chunks: list[tuple[str, int, bytes]] = field(default_factory=list)
    n_rows: int = 0


def plan_messages(messages: list[ShareMessage], settings: Settings) -> dict[int, list[MessagePlan]]:
    """Partition -> the messages' chunks there (pure)."""
    deg = settings.region_deg
    out: dict[int, dict[int, MessagePlan]] = defaultdict(dict)
    partition_cache: dict[str, int] = {}
    for index, msg in enumerate(messages):
        for t_s, own, sensed in msg.samples():
            step = step_of(t_s)
            groups: dict[str, tuple[list[str], list[float], list[float], list[int]]] = {}
            vids = target_ids(msg.cav_id, [o.object_id for o in sensed])
            rows = [(msg.cav_id, own.lon, own.lat, 1)] + [
                (vid, o.lon, o.lat, 0) for vid, o in zip(vids, sensed, strict=True)
            ]
            for vid, lon, lat, is_own in rows:
                region = f"{math.floor(lat / deg)}_{math.floor(lon / deg)}"
                g = groups.get(region)
                if g is None:
                    g = groups[region] = ([], [], [], [])
                g[0].append(vid)
                g[1].append(lon)
                g[2].append(lat)
                g[3].append(is_own)
            for region, (v, lon, lat, own_flags) in groups.items():
                partition = partition_cache.get(region)
                if partition is None:
                    partition = partition_cache[region] = keys.partition_of(region, settings.partitions)
                plan = out[partition].get(index)
                if plan is None:
                    plan = out[partition][index] = MessagePlan(index, msg.cav_id, msg.seq)
                plan.chunks.append((region, step, orjson.dumps([msg.cav_id, v, lon, lat, own_flags])))
                plan.n_rows += len(v)
    return {p: list(plans.values()) for p, plans in out.items()}


def decode_chunk(chunk: bytes) -> tuple[str, list[str], list[float], list[float], list[int]]:
    cav_id, vids, lons, lats, own = orjson.loads(chunk)
    return cav_id, vids, lons, lats, own


class ShareStore:
    """Applies validated messages to Redis (see the module docstring)."""

    def __init__(self, client: aioredis.Redis, settings: Settings) -> None:
        self.client = client
        self.settings = settings
        self._script = client.register_script(INGEST_LUA)

    def _call_args(
        self, partition: int, plans: list[MessagePlan], now_ms: int
    ) -> tuple[list[str], list[Any]]:
        s = self.settings
        key_list: list[str] = [keys.due_stream(partition)]
        argv: list[Any] = [
            now_ms,
            int(s.obs_ttl_s * 1000),
            int(s.replay_ttl_s * 1000),
            DUE_STREAM_MAXLEN,
            len(plans),
        ]
        for plan in plans:
            key_list.append(keys.replay_guard(partition, plan.cav_id, plan.seq))
            argv.append(len(plan.chunks))
            for region, step, chunk in plan.chunks:
                key_list.append(keys.obs_list(partition, region, step))
                key_list.append(keys.step_mark(partition, region, step))
                argv.extend((region, step, chunk))
        return key_list, argv

    async def apply(self, messages: list[ShareMessage], now_ms: int | None = None) -> list[ShareAck]:
        now_ms = int(time.time() * 1000) if now_ms is None else now_ms
        plan = plan_messages(messages, self.settings)
        applied = [False] * len(messages)
        rows = [0] * len(messages)
        pipe = self.client.pipeline(transaction=False)
        order: list[list[MessagePlan]] = []
        for partition, plans in plan.items():
            key_list, argv = self._call_args(partition, plans, now_ms)
            await self._script(keys=key_list, args=argv, client=pipe)
            order.append(plans)
        results = await pipe.execute() if order else []
        for plans, flags in zip(order, results, strict=True):
            for p, flag in zip(plans, flags, strict=True):
                if int(flag):
                    applied[p.index] = True
                    rows[p.index] += p.n_rows
        return [
            ShareAck(
                cav_id=m.cav_id,
                seq=m.seq,
                status="accepted" if applied[i] else "duplicate",
                observations=rows[i],
            )
            for i, m in enumerate(messages)
        ]
