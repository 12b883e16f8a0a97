"""Ingestion: validated CAV messages -> raw observation windows in Redis, and due work for the workers.

Pure part (`check_limits`, `plan_messages`): the settings-dependent checks (422 reasons) and the
mapping of each message onto the store: every position (the CAV's own fix and each sensed object,
after association) goes to the region tile that holds it (`services.keys.region_of`) and to the
global 10 Hz step `round(t * 10)` (half up); the rows of one (message, region, step) form one chunk
`orjson([cav_id, [vehicle ids], [lon], [lat], [own 0/1]])`. Positions stay WGS84 in the store; the
worker converts them to the local metric frame of the region it processes (`services.geo`).

Store (`ShareStore.apply`): one Lua script call per partition touched (one slot: every key carries
the partition's hash tag), atomic per partition, all of a request's in one pipeline (`services.lua`).
For each message, in order:

1. `HSETNX hv:{p}:guards:<cav>:<seq // 64> <seq> <digest>` (then `PEXPIRE` replay_ttl: a seq is
   remembered at least replay_ttl_s, at most 64 of the CAV's send intervals longer), the digest
   being a hash of what the message writes in this partition: if the guard exists the message was
   applied to this partition before -> nothing more: a duplicate when the digests match (a retry,
   never applied twice), a conflict when they differ (the sender reused a seq for other content,
   e.g. a CAV restarted with its counter at 0: refused, said so, instead of dropped as a
   "duplicate").
2. else its chunks join those of the request's other new messages: per region step ONE list element
   `[chunk, chunk, ...]` is RPUSHed on `hv:{p}:obs:<region>:<step>` (TTL `obs_ttl_s`; the worker
   reads each element once), and for a region step seen for the first time (`SET NX` of its mark),
   or any that holds a past sample (a late notice), `{r, s, ms, l}` is XADDed to the due stream (l:
   the API's layout, `services.deployment.layout_tag`, which a worker of another layout skips); a
   region step seen for the first time also puts its region in the partition's index
   `hv:{p}:regions` (score -1 until a worker commits it), so the workers' halos know it.

Because the guard and the data are written in one script, a message is applied to a partition
exactly once or not at all; validation happens before any write, so nothing of a rejected message
is stored. A message whose positions span two partitions (a region border) is applied per
partition; a crash between the two calls leaves the retry to apply only the missing part. Per
partition too is the conflict check: a reused seq is caught in each partition where the first
message wrote, and applied in one where it did not (no cross-partition guard: that would cost every
request a second round trip; the ack then says "conflict" with the positions it stored).
Fusion additionally keeps only a CAV's latest report of a vehicle per step (`services.fusion`).

When is a step due? Observations of step n arrive from many CAVs in separate requests. The due
entry carries the time the step's first observation arrived at the API, on Redis's clock (this
host's plus its offset to TIME, `redis_client.RedisClock`: the one clock the service keeps time by,
whatever its hosts' clocks say); the worker treats the step as
due `due_grace_ms` after that, or at once when an entry for a later step of the same region arrives,
a step whose predecessor is missing waiting up to `reorder_wait_ms` for it (see `services.worker`).
Later observations of a step already processed still join the history used by later predictions,
but the step's detector update is not redone.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from typing import Any

import orjson

from api.schemas import STEP_HZ, STEP_S, ShareMessage, step_of
from services import keys, redis_client
from services.association import target_ids
from services.deployment import ApiLayoutCheck, layout_tag
from services.lua import SERVER_MS_LUA, LuaScript, ScriptCall, run_scripts_async
from services.redis_client import AsyncClient
from services.settings import Settings

INGEST_LUA = LuaScript(SERVER_MS_LUA + """
local now_ms, obs_ttl, replay_ttl, maxlen, due_keep = ARGV[1], ARGV[2], ARGV[3], ARGV[4], ARGV[5]
local n_slots, n_msg, layout = tonumber(ARGV[6]), tonumber(ARGV[7]), ARGV[8]
local a = 9
local due_added = false
local slot_region, slot_step, slot_past = {}, {}, {}
for s = 1, n_slots do
  slot_region[s], slot_step[s], slot_past[s] = ARGV[a], ARGV[a + 1], ARGV[a + 2]
  a = a + 3
end
local guards = 1 + 2 * n_slots
local parts, out = {}, {}
for m = 1, n_msg do
  local n, seq, digest = tonumber(ARGV[a]), ARGV[a + 1], ARGV[a + 2]; a = a + 3
  local guard = KEYS[guards + m]
  if redis.call('HSETNX', guard, seq, digest) == 1 then
    redis.call('PEXPIRE', guard, replay_ttl)
    for c = 1, n do
      local s = tonumber(ARGV[a])
      local list = parts[s]
      if not list then list = {}; parts[s] = list end
      list[#list + 1] = ARGV[a + 1]
      a = a + 2
    end
    out[m] = 1
  else
    a = a + 2 * n
    -- 0: applied before with this content (a retry); -1: other content under a used seq
    if redis.call('HGET', guard, seq) == digest then out[m] = 0 else out[m] = -1 end
  end
end
local late = {}
for s = 1, n_slots do
  local list = parts[s]
  if list then
    -- a step its region has already detected (the index's score: its last committed step): stored
    -- for the history of later predictions, but its detection is not redone; said in the ack
    local done = redis.call('ZSCORE', KEYS[#KEYS], slot_region[s])
    if done and tonumber(done) >= tonumber(slot_step[s]) then late[#late + 1] = s end
    local obs_key, mark_key = KEYS[2 * s], KEYS[2 * s + 1]
    redis.call('RPUSH', obs_key, '[' .. table.concat(list, ',') .. ']')
    -- NX: the TTL runs from the step's first chunk; a later write (a late or re-sent sample of the
    -- same step) must not keep its raw positions alive past obs_ttl (privacy)
    redis.call('PEXPIRE', obs_key, obs_ttl, 'NX')
    local first = redis.call('SET', mark_key, now_ms, 'NX', 'PX', obs_ttl)
    if first then
      -- the region is known to the workers' halos (score -1: nothing committed yet) from its first data
      redis.call('ZADD', KEYS[#KEYS], 'NX', -1, slot_region[s])
      if redis.call('PTTL', KEYS[#KEYS]) < 0 then redis.call('PEXPIRE', KEYS[#KEYS], obs_ttl) end
    end
    if first or slot_past[s] == '1' then
      redis.call('XADD', KEYS[1], 'MAXLEN', '~', maxlen, '*',
                 'r', slot_region[s], 's', slot_step[s], 'ms', now_ms, 'l', layout)
      due_added = true
    end
  end
end
if due_added then
  -- acknowledged entries stay in a stream: without this cut the due stream would be a log of where
  -- CAVs posted, kept up to maxlen entries (days at low traffic). Entries older than due_keep point at
  -- data long expired. Exact (no '~', which kept up to a 100-entry node past due_keep): the cost is
  -- the entries trimmed, about one per entry added. And the stream itself expires due_keep after
  -- its last entry, else a partition gone quiet kept its last entries (no next XADD to trim them);
  -- the workers re-create its consumer group (NOGROUP) when it comes back.
  redis.call('XTRIM', KEYS[1], 'MINID', string.format('%.0f', server_ms() - tonumber(due_keep)))
  redis.call('PEXPIRE', KEYS[1], due_keep)
end
return {out, late}
""")

DUE_STREAM_MAXLEN = 1_000_000


def _error(loc: tuple[Any, ...], msg: str, value: Any = None) -> dict[str, Any]:
    return {"type": "value_error", "loc": loc, "msg": msg, "input": value}


def check_limits(
    messages: list[ShareMessage],
    settings: Settings,
    now_s: float,
    loc_prefix: tuple[Any, ...] = ("body",),
    indexed: bool = False,
) -> list[dict[str, Any]]:
    """The settings-dependent 422 reasons (coverage, sense range, clock skew, objects per sample, past
    samples), [] if none.

    `loc` of each reason: `loc_prefix` (+ the message's index when `indexed`) + the field.
    """
    errors: list[dict[str, Any]] = []
    skew = settings.max_clock_skew_s
    max_lat = keys.covered_lat_deg(settings.region_deg)
    for i, msg in enumerate(messages):
        loc = (*loc_prefix, i) if indexed else loc_prefix
        ahead = min(skew, settings.max_clock_ahead_s)
        # the bound that binds is named (ahead is capped by the skew); the offset to the ms, so that
        # one just past a limit never reads as the limit itself
        ahead_name = "HVWATCH_MAX_CLOCK_" + ("AHEAD_S" if ahead == settings.max_clock_ahead_s else "SKEW_S")
        if skew > 0 and msg.t - now_s > ahead:
            errors.append(
                _error(
                    (*loc, "t"),
                    f"t is {msg.t - now_s:+.3f} s ahead of the server clock (limit +{ahead:g} s, "
                    f"{ahead_name}: is the CAV's clock running fast?)",
                    msg.t,
                )
            )
        elif skew > 0 and now_s - msg.t > skew:
            errors.append(
                _error(
                    (*loc, "t"),
                    f"t is {msg.t - now_s:+.3f} s from the server clock (limit -{skew:g} s, "
                    "HVWATCH_MAX_CLOCK_SKEW_S)",
                    msg.t,
                )
            )
        errors.extend(_off_grid(msg, loc, settings.t_grid_tolerance_s))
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
        # the per-object reasons last: a reply lists the first reasons only (`api.app.MAX_REASONS`),
        # and "65 objects, at most 64" says more than 65 lines of one per object
        errors.extend(_beyond_coverage(msg, loc, max_lat))
        errors.extend(_beyond_sense_range(msg, loc, settings.max_sense_range_m))
    return errors


def _off_grid(msg: ShareMessage, loc: tuple[Any, ...], tolerance_s: float) -> list[dict[str, Any]]:
    """Sample times farther than `tolerance_s` from the 10 Hz grid, one reason each. Put on the
    nearest step (`step_of`), two samples 0.1 s apart half a step off the grid can fall on one step
    (the later replaces the earlier) and leave the next empty: positions dated up to 50 ms wrong."""
    if tolerance_s >= STEP_S / 2:
        return []  # every t is within half a step of the grid: the check is off
    errors = []
    times = [((*loc, "t"), msg.t)] + [((*loc, "past", j, "t"), p.t) for j, p in enumerate(msg.past)]
    limit_us = round(tolerance_s * 1e6)
    for field_loc, t in times:
        # in whole microseconds: t * 10 at ~1.8e9 s carries ~1e-7 s of float error, which decided
        # whether exactly 20 ms off passed
        off_us = round(t * 1e6) - step_of(t) * round(1e6 / STEP_HZ)
        if abs(off_us) > limit_us:
            errors.append(_error(field_loc, f"t is {off_us / 1000:+.3f} ms off the 10 Hz grid (limit "
                                 f"+-{tolerance_s * 1000:g} ms, HVWATCH_T_GRID_TOLERANCE_S): sample on the "
                                 "tenths of a second, or interpolate to them", t))
    return errors


def _samples(msg: ShareMessage, loc: tuple[Any, ...]) -> list[tuple[tuple[Any, ...], Any]]:
    """(loc, sample) of the message's own sample and of each past one: where their reasons point."""
    return [(loc, msg)] + [((*loc, "past", j), past) for j, past in enumerate(msg.past)]


def _beyond_coverage(msg: ShareMessage, loc: tuple[Any, ...], max_lat: float) -> list[dict[str, Any]]:
    """Positions poleward of the covered latitudes (`keys.covered_lat_deg`), one reason each."""
    if abs(msg.own.lat) <= max_lat and all(abs(o.lat) <= max_lat for o in msg.sensed) and not msg.past:
        return []  # the hot path: nothing to report, no reasons built
    errors = []
    for where, sample in _samples(msg, loc):
        positions = [((*where, "own", "lat"), sample.own.lat)]
        positions += [((*where, "sensed", k, "lat"), obj.lat) for k, obj in enumerate(sample.sensed)]
        for field_loc, lat in positions:
            if abs(lat) > max_lat:
                reason = f"latitude {lat:g} is beyond the covered +-{max_lat:.4f} degrees (tiles too narrow)"
                errors.append(_error(field_loc, reason, lat))
    return errors


def _beyond_sense_range(msg: ShareMessage, loc: tuple[Any, ...], range_m: float) -> list[dict[str, Any]]:
    """Sensed objects more than `range_m` north-south or east-west of their sample's own fix, one
    reason each. No sensor sees that far, and an object costs the store a region tile step of its
    own: without the check one 4 MB request could spread 90,000 objects over as many tiles (and the
    worker's backlog for minutes)."""
    errors = []
    max_dlat = range_m / keys.M_PER_DEG
    for where, sample in _samples(msg, loc):
        lat0, lon0 = sample.own.lat, sample.own.lon
        max_dlon = max_dlat / max(math.cos(math.radians(lat0)), 1e-6)
        for k, obj in enumerate(sample.sensed):
            dlon = obj.lon - lon0
            if dlon > 180.0:  # across the antimeridian
                dlon -= 360.0
            elif dlon < -180.0:
                dlon += 360.0
            if abs(obj.lat - lat0) > max_dlat or abs(dlon) > max_dlon:
                reason = (f"sensed object is more than {range_m:g} m from the CAV's own fix "
                          f"(HVWATCH_MAX_SENSE_RANGE_M)")
                errors.append(_error((*where, "sensed", k), reason, {"lat": obj.lat, "lon": obj.lon}))
    return errors


@dataclass
class PartitionPlan:
    """What one request writes in one partition: its (region, step) slots and each message's chunks."""

    slots: dict[tuple[str, int], int] = field(default_factory=dict)  # (region, step) -> slot index
    past: list[bool] = field(default_factory=list)  # per slot: holds a past sample (a late notice)
    messages: list[int] = field(default_factory=list)  # message index
    chunks: list[list[tuple[int, bytes]]] = field(default_factory=list)  # per message: (slot, chunk)
    rows: list[int] = field(default_factory=list)  # per message: positions

    def add(self, index: int, region: str, step: int, chunk: bytes, n_rows: int, is_past: bool) -> None:
        slot = self.slots.get((region, step))
        if slot is None:
            slot = self.slots[(region, step)] = len(self.past)
            self.past.append(False)
        self.past[slot] = self.past[slot] or is_past
        if not self.messages or self.messages[-1] != index:
            self.messages.append(index)
            self.chunks.append([])
            self.rows.append(0)
        self.chunks[-1].append((slot, chunk))
        self.rows[-1] += n_rows


def plan_messages(messages: list[ShareMessage], settings: Settings) -> dict[int, PartitionPlan]:
    """Partition -> what the messages write there (pure). Chunks: `orjson([cav, vids, lon, lat, own])`."""
    deg = settings.region_deg
    plans: dict[int, PartitionPlan] = {}
    partition_cache: dict[str, int] = {}
    for index, msg in enumerate(messages):
        cav = msg.cav_id
        for k, (t_s, own, sensed) in enumerate(msg.samples()):
            step = step_of(t_s)
            vids = [cav, *target_ids(cav, [o.object_id for o in sensed])]
            lons = [own.lon, *(o.lon for o in sensed)]
            lats = [own.lat, *(o.lat for o in sensed)]
            owns = [1] + [0] * len(sensed)
            tiles = keys.regions_of(lats, lons, deg)
            if len(set(tiles)) == 1:
                groups = {tiles[0]: (vids, lons, lats, owns)}
            else:
                groups = {}
                for tile, v, lo, la, ow in zip(tiles, vids, lons, lats, owns, strict=True):
                    g = groups.setdefault(tile, ([], [], [], []))
                    g[0].append(v)
                    g[1].append(lo)
                    g[2].append(la)
                    g[3].append(ow)
            for region, (v, lo, la, ow) in groups.items():
                partition = partition_cache.get(region)
                if partition is None:
                    partition = partition_cache[region] = keys.partition_of(region, settings.partitions)
                plan = plans.get(partition)
                if plan is None:
                    plan = plans[partition] = PartitionPlan()
                plan.add(index, region, step, orjson.dumps([cav, v, lo, la, ow]), len(v), is_past=k > 0)
    return plans


def decode_element(element: bytes) -> list[list[Any]]:
    """One element of an observation list: the chunks `[cav, vids, lon, lat, own]` of one request."""
    return orjson.loads(element)


def _slot_names(plan: PartitionPlan) -> list[bytes]:
    """What names each of a plan's slots in its messages' digests."""
    return [f"{region}:{step}:".encode() for region, step in plan.slots]


def _digest(slot_names: list[bytes], chunks: list[tuple[int, bytes]]) -> bytes:
    """What a message writes in one partition, hashed (its replay guard's value): the same content
    gives the same chunks (orjson of the same floats), whatever request carries it."""
    h = hashlib.blake2b(digest_size=12)
    for slot, chunk in chunks:
        h.update(slot_names[slot])
        h.update(chunk)
    return h.digest()


class RegionStepLimit(ValueError):
    """A request whose positions fall on more (region, step) pairs than `max_region_steps_per_request`
    (nothing of it is written)."""

    def __init__(self, n_region_steps: int, limit: int) -> None:
        super().__init__(f"the positions fall on {n_region_steps} (region tile, 10 Hz step) pairs, at "
                         f"most {limit} per request (HVWATCH_MAX_REGION_STEPS_PER_REQUEST): split it")
        self.n_region_steps = n_region_steps


class ShareStore:
    """Applies validated messages to Redis (see the module docstring)."""

    def __init__(self, client: AsyncClient, settings: Settings) -> None:
        self.client = client
        self.settings = settings
        self.clock = redis_client.RedisClock()  # arrivals stamped on Redis's clock, without a round trip
        self.layout = ApiLayoutCheck(client, settings)  # nothing is written under another layout
        self.layout_tag = layout_tag(settings)  # in every due entry: a worker of another layout skips it

    def _call_args(
        self, partition: int, plan: PartitionPlan, messages: list[ShareMessage], now_ms: int
    ) -> tuple[list[str], list[Any]]:
        s = self.settings
        key_list: list[str] = [keys.due_stream(partition)]
        argv: list[Any] = [
            now_ms,
            int(s.obs_ttl_s * 1000),
            int(s.replay_ttl_s * 1000),
            DUE_STREAM_MAXLEN,
            int(s.state_ttl_s * 1000),  # due entries kept (acknowledged or not) at most this long
            len(plan.past),
            len(plan.messages),
            self.layout_tag,
        ]
        for (region, step), slot in plan.slots.items():
            key_list.append(keys.obs_list(partition, region, step))
            key_list.append(keys.step_mark(partition, region, step))
            argv.extend((region, step, int(plan.past[slot])))
        slot_names = _slot_names(plan)
        for index, chunks in zip(plan.messages, plan.chunks, strict=True):
            msg = messages[index]
            guard_key, guard_field = keys.replay_guard(partition, msg.cav_id, msg.seq)
            key_list.append(guard_key)
            argv.append(len(chunks))
            argv.append(guard_field)
            argv.append(_digest(slot_names, chunks))
            for slot, chunk in chunks:
                argv.append(slot + 1)
                argv.append(chunk)
        key_list.append(keys.region_index(partition))
        return key_list, argv

    async def already_applied(self, messages: list[ShareMessage]) -> list[bool]:
        """Whether each message was applied before with this content (its replay guard holds its
        digest in every partition it writes): a retry, which stores nothing (read only)."""
        pipe = self.client.pipeline(transaction=False)
        asked: list[tuple[int, bytes]] = []
        for partition, plan in plan_messages(messages, self.settings).items():
            slot_names = _slot_names(plan)
            for index, chunks in zip(plan.messages, plan.chunks, strict=True):
                pipe.hget(*keys.replay_guard(partition, messages[index].cav_id, messages[index].seq))
                asked.append((index, _digest(slot_names, chunks)))
        applied = [True] * len(messages)  # every message writes somewhere: its own fix
        for (index, digest), stored in zip(asked, await pipe.execute() if asked else [], strict=True):
            if stored != digest:
                applied[index] = False
        return applied

    async def apply(self, messages: list[ShareMessage]) -> list[dict[str, Any]]:
        """Write the messages; per message `api.schemas.ShareAck` fields as a plain dict (the hot path).
        Raises `RegionStepLimit`, before writing anything, for a request spread over too many region
        steps (200 messages in 200 tiles with 31 past samples each were 6,400 region steps, 8 s of a
        worker's time, for 386 kB)."""
        arrived_s = self.clock.wall_s()
        if self.clock.due():
            await self.clock.sync_async(self.client)
        now_ms = self.clock.now_ms(arrived_s)  # the arrival, on Redis's clock (the workers' time)
        plans = plan_messages(messages, self.settings)
        n_region_steps = sum(len(plan.slots) for plan in plans.values())
        if n_region_steps > self.settings.max_region_steps_per_request:
            raise RegionStepLimit(n_region_steps, self.settings.max_region_steps_per_request)
        await self.layout.check()  # DeploymentConflict: the workers would misread every key written
        applied = [False] * len(messages)
        rows = [0] * len(messages)
        order: list[PartitionPlan] = []
        calls: list[ScriptCall] = []
        for partition, plan in plans.items():
            key_list, argv = self._call_args(partition, plan, messages, now_ms)
            calls.append(ScriptCall(INGEST_LUA, key_list, argv))
            order.append(plan)
        # one pipeline of EVALSHAs (`services.lua`: no SCRIPT EXISTS round trip per request)
        results = await run_scripts_async(self.client, calls) if calls else []
        conflict = [False] * len(messages)
        late_steps: list[set[int]] = [set() for _ in messages]  # a sample's step, in any partition
        for plan, (flags, late_slots) in zip(order, results, strict=True):
            late = {int(s) - 1 for s in late_slots}
            step_of_slot = {slot: step for (_region, step), slot in plan.slots.items()} if late else {}
            for index, n_rows, flag, chunks in zip(plan.messages, plan.rows, flags, plan.chunks, strict=True):
                if int(flag) == 1:
                    applied[index] = True
                    rows[index] += n_rows
                    late_steps[index].update(step_of_slot[slot] for slot, _ in chunks if slot in late)
                elif int(flag) == -1:
                    conflict[index] = True
        return [
            {"cav_id": m.cav_id, "seq": m.seq,
             "status": "conflict" if conflict[i] else "accepted" if applied[i] else "duplicate",
             "observations": rows[i], "late_samples": len(late_steps[i])}
            for i, m in enumerate(messages)
        ]
