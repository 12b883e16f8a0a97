"""`hvwatch worker`: due region steps -> fused windows -> detector update and alarms -> ONNX predictions.

This module is the I/O layer (the loop over Redis); the per-region state it reads and commits
(frames, reports, blobs) and the pure rules on it (prediction error, hand-over) are `services.regions`.

Work. The API appends one entry `{r: region, s: step, ms: first arrival}` per region step to the
region's partition stream `hv:{p}:due` (`services.ingest`). Each worker owns a set of partitions
through leases (`hv:{p}:lease`, renewed every lease_ttl/3; partitions are spread over the live
workers by rank in `hv:workers`) and reads their streams through the consumer group `workers`, so a
region is handled by one worker at a time, in step order. When it takes a partition over it first
XAUTOCLAIMs every pending entry of the group (min idle 0: it holds the lease, so they are orphans
of a crashed or departed owner) and processes them before new ones; then it deletes the group's
consumers of workers gone (`DEAD_CONSUMERS_LUA`: each start names a new one). Every take-over,
give-up and lost lease is logged, once.

Due rule. A region step is due `due_grace_ms` after its first observation arrived, or at once when
an entry for a later step of the same region has arrived (data arrive in step order from a fleet,
so a later step means the earlier one is complete). Due entries of a read form a micro-batch,
processed in waves, one per step with every region due at that step, so a backlog (a restart, a
replay at max rate) is worked off in the same order as live data. With `worker_max_lag_s` set, a
region step whose first observation is older than that is shed: committed as it stands (its step is
decided, a neighbour's hold-back does not wait for it), neither fused, detected nor predicted, and
counted (an overloaded worker returns to real time instead of alarming later and later). Each wave is:

1. Fuse: for every region step, the raw chunks of the region and its 3 x 3 halo of tiles
   (active ones only) for samples n-30 ... n, read incrementally (LRANGE from what is already
   cached; steps older than `FRESH_STEPS` are final unless a late entry for them arrives), fused per
   vehicle (`services.fusion`) in the region's local metric frame (`services.geo`, origin at the
   tile centre). The targets of region R at n are the HVs whose fused position lies in R (so a
   vehicle seen from CAVs in two tiles is still one target of one region).
2. Detect (before inference, so an alarm waits only for Z(n)): e_n = ||Z(n) - mu|| with mu the
   first point of the prediction made at n-2 (stored in `hv:{p}:pred:<region>:<n-2>`), computed as
   `services.errors` does offline (target frame of n-2, float32); the detector state of each
   target (`services.detectors`, shipped calibration) is updated; alarms are built.
3. Publish, then commit, in one pipeline (a wave with alarms: two round trips, the commits once the
   publication is in, `_commit_wave`). The wave's alarms go first to the capped alarm stream
   `hv:{g}:alarms` through `PUBLISH_LUA`, at most once per region step: a region's alarms of step n
   are XADDed only if its publication mark (`hv:{g}:published:<region>`) is below n, and the
   mark moves to n (with alarms or none: a zombie worker whose commit is refused finds the step
   decided and publishes nothing). Then one `COMMIT_LUA` per region: only if the stored state is still
   at the step this worker read (`hv:{p}:state:<region>` field `step`), write the new state with
   the new step and the region's entry in its partition's index `hv:{p}:regions`, atomically. A
   redelivered entry whose step is at or below the committed step is never counted again; a state
   that moved on under us (a zombie worker) is not overwritten. This is the per-(target, step)
   idempotence: one region step is committed once, with all its targets, and its alarms are
   published once (a crash between the two scripts leaves the step to be redone: its alarms, the
   same, find the mark and are not published again). Two scripts because each touches one slot
   (Redis Cluster: `services.keys`); publishing first is what makes the crash safe, committing first
   could lose the alarms of a committed step.
4. Predict: model inputs from `services.windows.build_region_inputs` for every target seen at n and
   at n-30 (the offline rule of `services.errors`), the heading fallback being the target's last
   heading estimated from motion (as `models.dataset` does), in ONE predictor call (`models.runtime`,
   onnxruntime), the first point stored for step n + 2. A prediction is needed only two steps later,
   so with `worker_defer_predictions` (the default) the wave's predictions wait in `pending` while
   other region steps are due: every due step is detected and committed first, and the waiting
   predictions run, oldest first, in chunks of about `PREDICT_CHUNK_TARGETS` targets whenever no
   buffered step falls due before a chunk would be done (all of them before a wave whose detector
   reads them, before a partition is given up, and at shutdown). Under a
   fleet's burst (many regions falling due within a few ms) the last region's alarms no longer wait
   for the first regions' inference.

Then the batch's entries are XACKed, once its predictions are stored (in the round trip after the
last of them: Redis out of memory refuses a SET but not an XACK). A crash anywhere before XACK, or
Redis away (unreachable, or out of memory: `Worker.run_round`), leaves them pending: the next owner
reclaims them, skips the detector for committed steps and recomputes missing predictions
(deterministic), so at-least-once delivery never loses or double-counts a step.

Hand-over between regions: a target crossing into another tile continues with the freshest state
(largest last step) found among its new region and the halo, in memory when the same worker holds
both, else as committed in Redis, and only rows of steps before the one processed (a halo region
ahead in time, owned by a worker further on, holds later rows, which would count twice). A region
enters its partition's index with its first data (the ingest script, score -1 until its first
commit), so a worker's hold-back waits for a neighbour tile owned by another worker even before
that tile's first commit. Seams, documented: halo tiles become visible to a neighbour within one
index refresh (`REGIONS_REFRESH_S`); a crossing between regions owned by two workers that are out of
step (one waited `handoff_wait_ms` for the other) can lose (never double-count) the samples at the
crossing; two workers in step hand over exactly (tested). The antimeridian is
stitched: the tiles either side of lon 180 are each other's halo (`keys.neighbour_regions`), every
frame measures longitude differences modulo 360 (`services.geo`). Tiles narrower than
`keys.HALO_MARGIN_M` east-west (beyond latitude 87.4 degrees at the default `region_deg`,
`keys.covered_lat_deg`) are outside the service: the API refuses such positions (422).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import threading
import time
from collections import defaultdict, deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import redis
from redis.cluster import RedisCluster

from api.schemas import STEP_HZ, STEP_MS, STEP_S
from services import heap, keys, logs, redis_client, windows
from services.deployment import (
    DeploymentConflict,
    alive_configs,
    config_conflict,
    layout_tag,
    read_configs,
    worker_config,
)
from services.detectors import Detector, state_concat, state_take
from services.fusion import FusedStep, empty_step, fuse_step, tracks_of
from services.geo import from_target_frame, wrap_lon
from services.lua import SERVER_MS_LUA, LuaScript, ScriptCall, run_scripts
from services.regions import (
    HIST,
    Interner,
    PredBlob,
    RegionFrame,
    RegionState,
    TargetIndex,
    TileStep,
    TrackState,
    UnreadableBlob,
    adopt_fresher_rows,
    fresher_rows,
    parse_chunks,
    prediction_errors_m,
    track_rows,
)
from services.settings import Settings
from services.windows import HORIZON_STEPS
from services.worker_stats import BATCH_BUCKETS, LATENCY_BUCKETS_S, Stats

FRESH_STEPS = 10  # raw lists of the last 1 s are re-read for late reports
TRIM_EVERY_S = 10.0  # the alarm stream and the owned due streams are trimmed by age this often
PRUNE_EVERY_STEPS = 10  # the caches of raw reports and fused steps are cut back once per 1 s of steps
REGIONS_REFRESH_S = 0.25
POLL_NAP_S = 0.002  # while a region step waits for its grace deadline
PREDICT_CHUNK_TARGETS = 128  # waiting predictions run in chunks of about this many targets
CLUSTER_POLL_S = 0.005  # in cluster mode the due streams are polled (no blocking read across slots)
# The vehicle-id interner (~225 B per id) keeps only the ids its caches use once per forget window,
# and is reset if that is still more than this many: ~45 MB at most. Module level: a test lowers it.
INTERNER_MAX_IDS = 200_000
REDIS_RETRY_MIN_S, REDIS_RETRY_MAX_S = 0.5, 5.0  # Redis away: retries back off from 0.5 s to 5 s
# A due stream's consumer idle this many lease TTLs with nothing pending is a worker gone (each start
# names a new one): removed at a take-over. A live owner reads every round; a live non-owner's
# consumer has nothing pending and is recreated by its next read. Module level: a test lowers it.
DEAD_CONSUMER_IDLE_LEASES = 10.0
# Redis unreachable, or a cluster without a node for some slot: wait and take the partitions over again
# (Redis out of memory too, `out_of_memory`)
REDIS_AWAY = (
    redis.ConnectionError,
    redis.TimeoutError,
    redis.exceptions.ClusterError,
    redis.exceptions.RedisClusterException,
)

# KEYS: the region's state, its partition's region index, then the target index entries to write
# (`services.regions.TargetIndex`; one slot). ARGV: step read, new step, state blob, TTL ms, region,
# oldest step the index keeps, the entries' TTL ms. Returns 1, or 0 when the stored state is not at
# the step read or the new step is not after it (a commit never moves a region back). The region
# index forgets regions committed last before the forget window (their targets would all be dropped
# at their next commit): it would otherwise only grow while its partition is busy (every worker reads
# it for the active regions of its halos; it is also a log of when a tile had traffic).
COMMIT_LUA = LuaScript("""
local cur = redis.call('HGET', KEYS[1], 'step')
if not cur then cur = '-1' end
if cur ~= ARGV[1] or tonumber(ARGV[2]) <= tonumber(cur) then return 0 end
redis.call('HSET', KEYS[1], 'step', ARGV[2], 'blob', ARGV[3])
redis.call('PEXPIRE', KEYS[1], ARGV[4])
redis.call('ZADD', KEYS[2], 'GT', ARGV[2], ARGV[5])
redis.call('ZREMRANGEBYSCORE', KEYS[2], 0, '(' .. ARGV[6])
redis.call('PEXPIRE', KEYS[2], ARGV[4])
for i = 3, #KEYS do redis.call('SET', KEYS[i], ARGV[5], 'PX', ARGV[7]) end
return 1
""")

# KEYS: the alarm stream, then the publication mark of each region step's region
# (`keys.published_mark`; one slot). ARGV: stream cap, marks' TTL ms, alarms' lifetime ms, number of
# region steps, then per region step: step, number of alarms, and per alarm its number of fields and
# the fields. Returns per region step the alarms' stream ids, or 0 when already published. A mark
# is a key of its own, so it expires its TTL after the region's last publication (fields of one
# hash would live as long as any region publishes). Alarms older than their lifetime are trimmed by
# id (the ids are the server's clock in ms, so the cut is the server's TIME too), and the stream
# expires that long after its last.
PUBLISH_LUA = LuaScript(SERVER_MS_LUA + """
local out = {}
local added = false
local a = 5
for r = 1, tonumber(ARGV[4]) do
  local step, n_alarms = tonumber(ARGV[a]), tonumber(ARGV[a + 1])
  a = a + 2
  local mark = tonumber(redis.call('GET', KEYS[r + 1]) or '-1')
  local ids = {}
  for i = 1, n_alarms do
    local n = tonumber(ARGV[a]); a = a + 1
    if step > mark then
      local fields = {}
      for j = 1, n do fields[j] = ARGV[a + j - 1] end
      ids[i] = redis.call('XADD', KEYS[1], 'MAXLEN', '~', ARGV[1], '*', unpack(fields))
      added = true
    end
    a = a + n
  end
  if step > mark then
    redis.call('SET', KEYS[r + 1], step, 'PX', ARGV[2])
    out[r] = ids
  else
    out[r] = 0
  end
end
if added then
  -- exact (no '~'): a node of 100 entries would otherwise keep alarms past their lifetime; the cost
  -- is the entries trimmed, about one per alarm added
  redis.call('XTRIM', KEYS[1], 'MINID', string.format('%.0f', server_ms() - tonumber(ARGV[3])))
  redis.call('PEXPIRE', KEYS[1], ARGV[3])
end
return out
""")

# KEYS: a stream. ARGV: the lifetime of its entries, ms. Drops the entries older than that (exact MINID
# by the server's clock); a stream that does not exist stays so.
TRIM_BY_AGE_LUA = LuaScript(SERVER_MS_LUA + """
return redis.call('XTRIM', KEYS[1], 'MINID', string.format('%.0f', server_ms() - tonumber(ARGV[1])))
""")

# KEYS: a due stream. ARGV: the group, this worker's consumer, the idle bound ms. Deletes the group's
# other consumers with nothing pending and idle longer than the bound (checked and deleted at once: a
# consumer that reads meanwhile is never deleted with its entries); returns how many.
DEAD_CONSUMERS_LUA = LuaScript("""
local n = 0
for _, c in ipairs(redis.call('XINFO', 'CONSUMERS', KEYS[1], ARGV[1])) do
  local f = {}
  for i = 1, #c, 2 do f[c[i]] = c[i + 1] end
  if f['name'] ~= ARGV[2] and f['pending'] == 0 and f['idle'] > tonumber(ARGV[3]) then
    redis.call('XGROUP', 'DELCONSUMER', KEYS[1], ARGV[1], f['name'])
    n = n + 1
  end
end
return n
""")

LEASE_LUA = """
local cur = redis.call('GET', KEYS[1])
if not cur then redis.call('SET', KEYS[1], ARGV[1], 'PX', ARGV[2]); return 1 end
if cur == ARGV[1] then redis.call('PEXPIRE', KEYS[1], ARGV[2]); return 1 end
return 0
"""

RELEASE_LUA = """
if redis.call('GET', KEYS[1]) == ARGV[1] then return redis.call('DEL', KEYS[1]) end
return 0
"""


def log(message: str) -> None:
    logs.log("worker", message)


def out_of_memory(exc: BaseException) -> bool:
    """Redis refused a write at its maxmemory (noeviction): redis-py's OutOfMemoryError, raised as it
    is from a pipeline or a script's EVALSHA, or the same reply wrapped in a plain ResponseError (a
    script's error on older servers), recognised by its text."""
    return isinstance(exc, redis.exceptions.OutOfMemoryError) or (
        isinstance(exc, redis.ResponseError) and "used memory > 'maxmemory'" in str(exc)
    )


def read_only(exc: BaseException) -> bool:
    """Redis refused a write for its role or its disk: a replica (READONLY: the URL names a node a
    failover demoted) or a failed RDB save with stop-writes-on-bgsave-error (MISCONF). Like out of
    memory, every worker would otherwise die on it in turn."""
    return isinstance(exc, redis.exceptions.ReadOnlyError) or (
        isinstance(exc, redis.ResponseError) and str(exc).lstrip("-").startswith(("READONLY", "MISCONF"))
    )


# ----------------------------------------------------------------------------------------- models


def load_models(settings: Settings) -> tuple[Any, Detector]:
    """The h = 1 predictor (`models.runtime`: onnxruntime, or numpy for `cv`) and the shipped detector."""
    from models.runtime import load_predictor
    from services.calibrate import load_detector

    predictor = load_predictor(
        settings.scenario,
        settings.predictor,
        horizon_points=1,
        directory=settings.artifacts_dir,
        threads=settings.onnx_threads,
        verify_sha256=True,  # the graph its card and calibration describe, not one copied over it
    )
    detector = load_detector(
        settings.scenario,
        settings.predictor,
        settings.detector,
        settings.noise_level,
        settings.alpha,
        settings.artifacts_dir,
    )
    return predictor, detector


def lane_width_note(settings: Settings) -> str | None:
    """A line for the worker's log when the roads served (HVWATCH_LANE_WIDTH_M) are not as wide as
    the predictor's training roads: the neighbour rule follows the roads served (right), but the
    model has not seen their geometry, and the published figures are for its training roads."""
    from models.runtime import LANE_WIDTH_TOLERANCE_M, trained_lane_width_m

    trained = trained_lane_width_m(settings.scenario, settings.predictor, settings.artifacts_dir)
    if trained is None or abs(trained - settings.lane_width_m) <= LANE_WIDTH_TOLERANCE_M:
        return None
    return (f"note: HVWATCH_LANE_WIDTH_M = {settings.lane_width_m:g} m (the roads served) but "
            f"{settings.scenario}-{settings.predictor} was trained on {trained:g} m lanes: neighbours are "
            f"chosen on the roads served; the README's and reports/' figures are for {trained:g} m lanes")


# ------------------------------------------------------------------------------------------ worker


@dataclass
class DueEntry:
    ids: list[bytes]
    first_ms: int


@dataclass
class Item:
    """One region step of a wave."""

    partition: int
    region: str
    step: int
    first_ms: int
    detect: bool = True
    shed: bool = False  # too late (`worker_max_lag_s`): committed unchanged, neither detected nor predicted


@dataclass
class PendingWave:
    """A detected and committed wave whose predictions wait (`Worker._predict_pending`)."""

    step: int
    items: list[Item]  # its region steps still without a prediction
    snapshots: dict[tuple[str, int], tuple]
    batch: int  # the batch (`Worker.process` call) that detected it
    # the batch's due entries, on its last wave: acknowledged once that wave (and so, oldest first,
    # every wave before it) is predicted and stored
    acks: dict[int, list[bytes]] = field(default_factory=dict)


class Worker:
    def __init__(
        self,
        settings: Settings,
        name: str | None = None,
        client: redis.Redis | None = None,
        models: tuple[Any, Detector] | None = None,
    ) -> None:
        self.settings = settings
        self.name = name or f"{socket.gethostname()}-{os.getpid()}"
        self.client = client or redis_client.sync_client(settings)
        # the service keeps time by Redis's clock (the due entries' arrival times are on it): this
        # host's clock plus the offset measured at each heartbeat, so a host clock off by seconds
        # neither delays the due grace nor misdates alarms and heartbeats
        self.clock = redis_client.RedisClock()
        self.predictor, self.detector = models or load_models(settings)
        self._lease = self.client.register_script(LEASE_LUA)
        self._release = self.client.register_script(RELEASE_LUA)
        # what every process on this Redis must agree on (`services.deployment`), checked at each heartbeat
        self.config = worker_config(settings, self.predictor, self.detector)
        self.joined_ms: int | None = None  # when it joined the live workers (the first one's rules)
        self._heartbeat_ms: int | None = None  # its last heartbeat (Redis's clock)
        self._away_since_heartbeat = False  # Redis was away since then (`_away`): its place is kept
        self.layout_tag = layout_tag(settings)
        self.foreign_layouts: set[bytes] = set()  # layouts of skipped due entries, logged once each
        self.interner = Interner()
        self.interner_resets = 0
        self._worked_at = time.monotonic()  # the last round that processed or predicted something
        self._pruned_step = 0  # the newest step when `_prune` last cut the caches of raw reports back
        self._interner_from_step: int | None = None  # the newest step when the interner was made
        self.restarted_regions: set[str] = set()  # logged once each (`_state_from_blob`)
        self.target_index = TargetIndex()  # the entries of GET /v1/targets' index this worker wrote
        self.tiles: dict[tuple[str, int], TileStep] = {}
        self.final: set[tuple[str, int]] = set()
        self.fused: dict[tuple[str, int], tuple[tuple[Any, ...], FusedStep, np.ndarray]] = {}
        self.preds: dict[tuple[str, int], PredBlob | None] = {}
        self.frames: dict[str, RegionFrame] = {}
        self.neighbours: dict[str, list[str]] = {}  # region -> its 3 x 3 block (fixed geometry)
        self.owned: set[int] = set()
        self.held: set[int] = set()  # the partitions last logged as this worker's (`_log_ownership`)
        self.buffer: dict[tuple[int, str], dict[int, DueEntry]] = defaultdict(dict)
        self.committed: dict[str, int] = {}
        self.held_since: dict[tuple[str, int], float] = {}
        self.held_counted: set[tuple[str, int]] = set()  # region steps held and counted in held_steps
        self.held_for_another_worker = False  # the last hold-back waited for another worker's region
        self.active: set[str] = set()
        self._active_at = 0.0
        self._rebalance_at = 0.0
        self._trim_at = 0.0  # when `_trim_by_age` runs next (monotonic s)
        self.stats = Stats()
        self.stop_event = threading.Event()
        # detected waves waiting for their predictions, oldest first
        self.pending: deque[PendingWave] = deque()
        self._batch = 0
        self._chunk_ms = 0.0  # how long the last chunk of waiting predictions took
        self.cluster_mode: bool | None = None  # Redis in cluster mode (asked at the first read)
        # Redis away (`run_round`): since when, why ("unreachable" or "out of memory"), next wait
        self.away_since: float | None = None
        self.away_kind: str | None = None
        self.retry_wait_s = REDIS_RETRY_MIN_S
        self.redis_run_ids: frozenset[str] | None = None  # the server's (every node's) at the last check

    # ----------------------------------------------------------------------------- partitions

    def frame(self, region: str) -> RegionFrame:
        f = self.frames.get(region)
        if f is None:
            f = self.frames[region] = RegionFrame.of(region, self.settings.region_deg)
        return f

    def now_ms(self) -> int:
        """Redis's clock, as this worker estimates it (ms since the epoch)."""
        return self.clock.now_ms()

    def rebalance(self) -> None:
        """Heartbeat, then hold exactly the partitions of this worker's rank among the live ones.
        DeploymentConflict (nothing taken) when this worker may not run beside the others: another
        layout holds Redis, or a live worker that joined first runs another configuration."""
        self.clock.sync(self.client)  # at each heartbeat: the offset to Redis's clock
        now_ms = self.now_ms()
        ttl = self.settings.lease_ttl_ms
        lapsed = self._heartbeat_ms is not None and now_ms - self._heartbeat_ms > ttl
        if self._heartbeat_ms is None or (lapsed and not self._away_since_heartbeat):
            # first, or its heartbeats stopped longer than a lease while Redis answered it (it was
            # paused): the others ran without it meanwhile, and it joins after them. Cut off by an
            # outage it keeps its place: so a configuration once refused never comes into force while
            # a worker of the one in force lives (after a Redis restart a crash-looping refused worker
            # may reconnect first; a worker cut off alone comes back in force: stop old workers)
            self.joined_ms = now_ms
        config = {**self.config, "joined_ms": self.joined_ms, "heartbeat_ms": now_ms}
        # checked before it registers: a refused worker never shows among the live ones
        pipe = self.client.pipeline(transaction=False)
        pipe.zrange(keys.WORKERS, 0, -1, withscores=True)
        pipe.hgetall(keys.WORKER_CONFIGS)
        beats, raw = pipe.execute()
        beats = {name.decode(): at for name, at in beats}
        configs = read_configs(raw)
        # alive by each one's own heartbeat and lease (a reader's longer lease counted a dead worker
        # alive: it was given half the partitions, then "publishes no configuration" once pruned)
        others = alive_configs({n: c for n, c in configs.items() if n != self.name}, now_ms)
        fresh = {n for n, at in beats.items() if at >= now_ms - ttl}
        unconfigured = sorted(fresh - set(configs) - {self.name})  # live workers of an older version
        conflict = config_conflict(self.name, config, others, unconfigured)
        if conflict:
            raise DeploymentConflict(conflict)
        pipe = self.client.pipeline(transaction=False)
        # its configuration before its heartbeat: no reader sees it alive without one
        pipe.hset(keys.WORKER_CONFIGS, self.name, json.dumps(config, sort_keys=True))
        pipe.zadd(keys.WORKERS, {self.name: now_ms})
        pipe.zremrangebyscore(keys.WORKERS, "-inf", now_ms - 10 * ttl)
        gone = [n for n in configs if n not in beats and n != self.name]  # their heartbeats were pruned
        if gone:
            pipe.hdel(keys.WORKER_CONFIGS, *gone)
        pipe.execute()
        self._heartbeat_ms, self._away_since_heartbeat = now_ms, False
        alive = sorted({*others, self.name})
        rank = alive.index(self.name)
        desired = {p for p in range(self.settings.partitions) if p % len(alive) == rank}
        for p in sorted(self.owned - desired):
            self._predict_pending()  # waiting predictions may be of this partition's steps
            self._release(keys=[keys.lease(p)], args=[self.name])
            self.owned.discard(p)
            self._drop_partition(p)
        for p in sorted(desired):
            if self._lease(keys=[keys.lease(p)], args=[self.name, ttl]):
                if p not in self.owned:
                    self.owned.add(p)
                    self._take_over(p)
            elif p in self.owned:
                self._predict_pending()  # (its lease lapsed: another worker may already redo them)
                self.owned.discard(p)
                self._drop_partition(p)
        self._log_ownership(desired, len(alive))

    def _trim_by_age(self) -> None:
        """Drop the alarms older than alarms_ttl_s, and the entries of this worker's due streams older
        than state_ttl_s. Each stream is trimmed so whenever one is added to it, but a stream that
        went quiet kept its oldest entries until the key expired, its lifetime after its LAST entry:
        up to twice the documented lifetime (found by a privacy review); this bounds it to
        `TRIM_EVERY_S` more while a worker runs."""
        calls = [ScriptCall(TRIM_BY_AGE_LUA, [keys.ALARMS], [int(self.settings.alarms_ttl_s * 1000)])]
        calls += [ScriptCall(TRIM_BY_AGE_LUA, [keys.due_stream(p)], [int(self.settings.state_ttl_s * 1000)])
                  for p in sorted(self.owned)]
        run_scripts(self.client, calls)

    def _log_ownership(self, desired: set[int], n_alive: int) -> None:
        """One line per partition this worker no longer holds (given up by rank, or its lease lost: it
        was paused or cut off past the lease TTL and another worker took it); the take-overs log in
        `_take_over`. A partition taken again after an outage, its lease kept, is no transition."""
        for p in sorted(self.held - self.owned):
            if p in desired:
                holder = self.client.get(keys.lease(p))
                who = holder.decode() if holder else "no one"
                log(f"{self.name}: lost partition {p}: its lease lapsed (this worker paused or cut off "
                    f"longer than {self.settings.lease_ttl_ms} ms), held by {who} now")
            else:
                log(f"{self.name}: gave partition {p} up (another's by rank among {n_alive} live workers)")
        self.held &= self.owned

    def _drop_partition(self, partition: int) -> None:
        self.target_index.drop(partition)
        for key in [k for k in self.buffer if k[0] == partition]:
            del self.buffer[key]
        # the held steps of its regions are the new owner's to wait for (and count) now
        n = self.settings.partitions
        for key in [k for k in self.held_since if keys.partition_of(k[0], n) == partition]:
            del self.held_since[key]
        self.held_counted = {k for k in self.held_counted if keys.partition_of(k[0], n) != partition}

    def _take_over(self, partition: int) -> None:
        stream = keys.due_stream(partition)
        try:
            self.client.xgroup_create(stream, keys.GROUP, id="0", mkstream=True)
        except redis.ResponseError as exc:
            if "BUSYGROUP" not in str(exc):
                raise
        start = "0-0"
        reclaimed = 0
        while True:
            next_start, entries, deleted = self.client.xautoclaim(
                stream, keys.GROUP, self.name, 0, start, count=1000
            )
            if deleted:
                self.client.xack(stream, keys.GROUP, *deleted)
            self._buffer_entries(partition, entries)
            reclaimed += len(entries)
            start = next_start.decode() if isinstance(next_start, bytes) else next_start
            if start == "0-0":
                break
        bound_ms = DEAD_CONSUMER_IDLE_LEASES * self.settings.lease_ttl_ms
        removed = run_scripts(self.client, [ScriptCall(DEAD_CONSUMERS_LUA, [stream],
                                                       [keys.GROUP, self.name, bound_ms])])[0]
        done = []
        if reclaimed:
            self.stats.add("reclaimed", reclaimed)
            done.append(f"reclaimed {reclaimed} pending entries (XAUTOCLAIM)")
        if removed:
            done.append(f"removed {removed} consumers of workers gone (idle over {bound_ms / 1000:g} s, "
                        "nothing pending)")
        if partition not in self.held:
            self.held.add(partition)
            log(f"{self.name}: took partition {partition} over" + (f": {'; '.join(done)}" if done else ""))
        elif done:
            log(f"{self.name}: partition {partition}: {'; '.join(done)}")

    def _buffer_entries(self, partition: int, entries: list[tuple[bytes, dict[bytes, bytes]]]) -> None:
        foreign: list[bytes] = []
        for entry_id, fields in entries:
            if not fields:
                continue
            layout = fields.get(b"l")
            if layout is not None and layout.decode() != self.layout_tag:
                foreign.append(entry_id)  # an API of another layout wrote it: its names mean other tiles
                if layout not in self.foreign_layouts:
                    self.foreign_layouts.add(layout)
                    log(f"{self.name}: skipping due entries written under layout {layout.decode()} "
                        f"(HVWATCH_REGION_DEG/HVWATCH_PARTITIONS; this worker's: {self.layout_tag}): an "
                        "API runs another layout")
                continue
            region = fields[b"r"].decode()
            step = int(fields[b"s"])
            first_ms = int(fields[b"ms"])
            slot = self.buffer[(partition, region)]
            due = slot.get(step)
            if due is None:
                slot[step] = DueEntry([entry_id], first_ms)
            else:
                due.ids.append(entry_id)
                due.first_ms = min(due.first_ms, first_ms)
            self.active.add(region)
        if foreign:
            self.client.xack(keys.due_stream(partition), keys.GROUP, *foreign)
            self.stats.add("foreign_layout_entries", len(foreign))

    # ----------------------------------------------------------------------------------- loop

    def run(self) -> None:
        log(
            f"{self.name}: predictor {self.settings.scenario}-{self.settings.predictor}, detector "
            f"{self.detector.kind} (b = {self.detector.threshold:.3f}), {self.settings.partitions} partitions"
        )
        note = lane_width_note(self.settings)
        if note:
            log(f"{self.name}: {note}")
        try:
            while not self.stop_event.is_set():
                wait_s = self.run_round()
                if wait_s > 0:
                    self.stop_event.wait(wait_s)
        finally:
            self.shutdown()

    def run_round(self) -> float:
        """`run_once`, riding out Redis away: unreachable (or a cluster without a node for a slot), or
        out of memory (it refuses writes at maxmemory, every worker would otherwise die on it in
        turn). Returns how long to wait before the next round (0: none). An outage is logged when
        it begins, when its kind changes, and when it ends, not at every retry; nothing is lost
        (`forget_in_flight`)."""
        try:
            if self.away_since is not None or self.redis_run_ids is None:
                self._redis_restarted()  # at the first round, and at each reconnect only (an INFO)
            self.run_once()
        except REDIS_AWAY as exc:
            return self._away("unreachable", f"redis unavailable ({type(exc).__name__}: {exc})")
        except redis.ResponseError as exc:
            if out_of_memory(exc):
                return self._away("out of memory", (
                    f"redis out of memory, it refuses writes ({exc}): raise its maxmemory, or find what "
                    "fills it (the service's keys all expire; it needs maxmemory-policy noeviction)"))
            if read_only(exc):
                return self._away("read-only", (
                    f"redis refuses writes ({exc}): it is a replica (after a failover: point "
                    "HVWATCH_REDIS_URL at the primary) or its persistence failed (MISCONF)"))
            raise
        if self.away_since is not None:
            again = "reachable again" if self.away_kind == "unreachable" else "accepts writes again"
            log(f"{self.name}: redis {again} after {time.monotonic() - self.away_since:.1f} s")
            self.away_since, self.away_kind, self.retry_wait_s = None, None, REDIS_RETRY_MIN_S
        return 0.0

    def _away(self, kind: str, message: str) -> float:
        """A round that met Redis away: log a new outage (or kind of it), forget what is in flight,
        and return the wait before the next round (backing off)."""
        if self.away_since is None:
            self.away_since = time.monotonic()
        self._away_since_heartbeat = True
        if kind != self.away_kind:
            self.away_kind = kind
            log(f"{self.name}: {message}; retrying, every {REDIS_RETRY_MIN_S:g} to {REDIS_RETRY_MAX_S:g} s")
        self.forget_in_flight()
        wait_s = self.retry_wait_s
        self.retry_wait_s = min(REDIS_RETRY_MAX_S, wait_s * 2)
        return wait_s

    def _redis_restarted(self) -> bool:
        """Whether Redis restarted without its data since the last check (at a reconnect, or a
        consumer group found missing): its run_id changed, and the due streams' consumer group is
        gone. Said once, with what it means; the caches of what Redis held are dropped with it."""
        if isinstance(self.client, RedisCluster):
            reply = self.client.info("server", target_nodes=RedisCluster.ALL_NODES)
        else:
            reply = self.client.info("server")
        run_ids = frozenset(str(info["run_id"]) for info in redis_client.info_per_server(reply, "run_id"))
        before, self.redis_run_ids = self.redis_run_ids, run_ids
        if run_ids != before:  # a server started anew (or first met) may have another configuration
            persistence = redis_client.disk_persistence(self.client)
            if persistence:
                log(f"{self.name}: redis {persistence}")
        if before is None or run_ids == before:
            return False
        # the partitions this worker held (every one, if none): their groups exist unless data was lost
        partitions = sorted(self.held) or range(self.settings.partitions)
        pipe = self.client.pipeline(transaction=False)
        for p in partitions:
            pipe.xinfo_groups(keys.due_stream(p))
        groups = [g for reply in pipe.execute(raise_on_error=False) if not isinstance(reply, Exception)
                  for g in reply]
        if any(g["name"] in (keys.GROUP, keys.GROUP.encode()) for g in groups):
            log(f"{self.name}: redis restarted (new run_id) with its data")
            return False
        log(f"{self.name}: redis restarted and lost its data (new run_id, no consumer group on the due "
            "streams): the detector states it held restart at zero, and the due work, predictions and "
            "alarms it held are gone (the service's Redis keeps nothing on disk)")
        self.forget_in_flight()  # (the waiting predictions with it: `_forget_raw` has none to make)
        self._forget_raw()
        self.committed.clear()
        self.target_index = TargetIndex()
        return True

    def forget_in_flight(self) -> None:
        """After a lost connection: drop what was read and not acknowledged, and take the partitions
        over again at the next round. Nothing is lost: the entries stay pending and are redelivered,
        commits are compare-and-set, alarms are published once per region step."""
        self.owned.clear()
        self.buffer.clear()
        # entries whose predictions were waiting stay pending: recomputed on redelivery
        self.pending.clear()
        self._rebalance_at = 0.0

    def shutdown(self) -> None:
        try:
            self._predict_pending()
        except redis.RedisError:
            pass  # their entries stay pending: the next owner recomputes them
        for p in sorted(self.owned):
            try:
                self._release(keys=[keys.lease(p)], args=[self.name])
            except redis.RedisError:
                pass
        if self.held:
            log(f"{self.name}: gave partitions {', '.join(map(str, sorted(self.held)))} up (stopping)")
        self.owned.clear()
        self.held.clear()
        try:
            self.client.zrem(keys.WORKERS, self.name)
            self.client.hdel(keys.WORKER_CONFIGS, self.name)
            self.stats.flush(self.client)
        except redis.RedisError:
            pass

    def run_once(self) -> int:
        """One read + the batch that is due; returns the number of region steps processed."""
        now = time.monotonic()
        if now >= self._rebalance_at:
            self.rebalance()
            self._rebalance_at = now + self.settings.lease_ttl_ms / 3000.0
        if now >= self._trim_at:
            self._trim_by_age()
            self._trim_at = now + TRIM_EVERY_S
        if self.owned:
            # Read every round (held-back steps must not stop newer entries from arriving). Block only
            # when nothing waits: Redis times blocked reads out at its `hz` resolution (100 ms by
            # default), too coarse for a grace deadline, so then poll and nap locally instead.
            block = self.settings.worker_block_ms if not (self.buffer or self.pending) else None
            try:
                reply = self._read_due(block)
            except redis.ResponseError as exc:
                # (a cluster pipeline's error says which command first: "Command # 2 (XREADGROUP ...) of
                # pipeline caused error: NOGROUP ...", which crashed every worker at a cluster's flush)
                if not str(exc).rsplit("caused error: ", 1)[-1].startswith(("NOGROUP", "UNBLOCKED")):
                    raise
                # the stream or its group vanished (a restart without the data, unnoticed; a flush; a
                # quiet partition's stream expired, state_ttl_s after its last entry): NOGROUP when it
                # was gone before the read, UNBLOCKED when it went during a blocking one; take over afresh
                if self._redis_restarted():
                    return 0  # (everything in flight forgotten: the partitions are taken over again)
                log(f"{self.name}: consumer group missing ({exc}); re-creating")
                for p in sorted(self.owned):
                    self._take_over(p)
                return 0
            for stream, entries in reply or []:
                name = stream.decode() if isinstance(stream, bytes) else stream
                partition = int(name.split("{p", 1)[1].split("}", 1)[0])
                self._buffer_entries(partition, entries)
        else:
            time.sleep(self.settings.worker_block_ms / 1000.0)
        now_ms = self.now_ms()
        items = self._due_items(now_ms)
        if items or self.pending:
            self._worked_at = time.monotonic()
        elif not self.buffer and time.monotonic() - self._worked_at > self.settings.obs_ttl_s:
            self._forget_raw()
        if not items:
            deadline = self._next_deadline_ms(now_ms)
            if self.pending and (deadline is None or deadline - now_ms >= self._chunk_ms):
                # nothing to detect before a chunk of the waiting predictions would be done: one chunk
                # (a step of a fleet's burst, due in a few ms, is detected first)
                started = time.perf_counter()
                self._predict_pending(PREDICT_CHUNK_TARGETS)
                self._chunk_ms = (time.perf_counter() - started) * 1000.0
            elif deadline is not None:
                time.sleep(min(POLL_NAP_S, max(0.0, (deadline - now_ms) / 1000.0)))
        if items:
            self.process(items)
        return len(items)

    def _read_due(self, block_ms: int | None) -> list[Any]:
        """New entries of every owned due stream: one XREADGROUP over all of them, or in cluster mode
        (where a multi-key read must stay within one slot) one per stream in a pipeline, not blocking:
        then a nap of at most `CLUSTER_POLL_S` stands for the block."""
        count = self.settings.worker_batch_max
        if self.cluster_mode is None:
            self.cluster_mode = redis_client.cluster_enabled(self.client)
        if not self.cluster_mode:
            streams = {keys.due_stream(p): ">" for p in sorted(self.owned)}
            return self.client.xreadgroup(keys.GROUP, self.name, streams, count=count, block=block_ms) or []
        pipe = self.client.pipeline(transaction=False)
        for p in sorted(self.owned):
            pipe.xreadgroup(keys.GROUP, self.name, {keys.due_stream(p): ">"}, count=count)
        reply = [stream for streams in pipe.execute() for stream in (streams or [])]
        if not reply and block_ms is not None:
            time.sleep(min(block_ms / 1000.0, CLUSTER_POLL_S))
        return reply

    def _next_deadline_ms(self, now_ms: int) -> int | None:
        """The next grace deadline after now of a buffered step (None: none ahead; a step past its
        deadline and still not due waits for something else: its predecessor, a neighbour)."""
        grace = self.settings.due_grace_ms
        ahead = [self._not_before_ms(step, e) + grace for slot in self.buffer.values()
                 for step, e in slot.items() if self._not_before_ms(step, e) + grace > now_ms]
        return min(ahead) if ahead else None

    def _not_before_ms(self, step: int, entry: DueEntry) -> int:
        """When a step's grace starts: its first report's arrival; on a live clock (the skew check
        on: message times are the server's time), when that report came before the step's grid time
        (a CAV's clock running fast, within the API's limit), the latest time an on-time report of
        it can have been sampled instead (its grid time + HVWATCH_T_GRID_TOLERANCE_S). Committed at
        the fast report's arrival (+ grace), the step would make every other CAV's reports of it,
        and of the steps before it, late: a region blind for as long as one clock runs fast (a lone
        early message, or one on every step). (The step's end, 50 ms, was waited for before samples
        had to be on the grid: 30 ms more for a clock 1 ms fast.)"""
        step_ms = step * STEP_MS
        if self.settings.max_clock_skew_s <= 0 or entry.first_ms >= step_ms:
            return entry.first_ms  # on time (replays: simulated time runs ahead of the wall clock)
        return step_ms + round(min(self.settings.t_grid_tolerance_s, STEP_S / 2) * 1000)

    def _due_items(self, now_ms: int) -> list[Item]:
        grace = self.settings.due_grace_ms
        live_clock = self.settings.max_clock_skew_s > 0
        items: list[Item] = []
        for (partition, region), slot in self.buffer.items():
            if not slot:
                continue
            # a later step's data means the earlier steps are complete, unless it is dated ahead
            latest = max((s for s in slot if not live_clock or s * STEP_MS <= now_ms), default=min(slot))
            expected = self.committed.get(region, -1) + 1
            for step in sorted(slot):
                entry = slot[step]
                if not (step < latest or now_ms >= self._not_before_ms(step, entry) + grace):
                    break  # steps stay in order within a region
                if 0 < expected < step and now_ms < entry.first_ms + self.settings.reorder_wait_ms:
                    # the step before has not arrived: requests may be applied out of order under load,
                    # so give it a moment rather than lose it (a region with a real gap waits once)
                    break
                # from when the step could be complete: its lag (shedding) and latency figures do not
                # count the wait of a step dated ahead for its own time
                items.append(Item(partition, region, step, self._not_before_ms(step, entry)))
                expected = step + 1
        # oldest steps first across regions (a lagging region is never starved by one ahead of it);
        # truncating this order keeps a prefix of every region's steps
        items.sort(key=lambda it: (it.step, it.region))
        return items[: self.settings.worker_batch_max]

    # -------------------------------------------------------------------------------- batches

    def _refresh_active(self) -> None:
        now = time.monotonic()
        if now - self._active_at >= REGIONS_REFRESH_S:
            pipe = self.client.pipeline(transaction=False)
            for index in keys.region_indexes(self.settings.partitions):
                pipe.zrange(index, 0, -1)
            # replaced, not added to: a region the index forgot (quiet past the forget window) leaves
            # the halos, else every halo read and the prune threshold kept growing with the fleet's past
            self.active = {r.decode() for members in pipe.execute() for r in members}
            self._active_at = now

    def _owns(self, region: str) -> bool:
        return keys.partition_of(region, self.settings.partitions) in self.owned

    def halo(self, region: str) -> list[str]:
        around = self.neighbours.get(region)
        if around is None:
            around = self.neighbours[region] = keys.neighbour_regions(region, self.settings.region_deg)
        return [r for r in around if r == region or r in self.active]

    def _hold_back(self, items: list[Item]) -> list[Item]:
        """Keep back the region steps whose halo neighbour has data at n - 1 but has not committed it,
        or, owned by another worker, had data at n - 2 but has not stored its predictions for n - 2.

        A target crossing from that neighbour must continue from its state after n - 1, and its error
        at n is against the neighbour's prediction made at n - 2; with both regions in this batch the
        waves keep the order, and this worker's own waiting predictions are made before a wave that
        reads them. Another worker commits a step before it predicts it (its predictions wait while
        steps are due), so its commit of n - 1 does not mean its predictions of n - 2 are stored.
        A step held longer than `handoff_wait_ms` goes ahead (a dead neighbour nobody takes over, or
        a neighbour's step shed undetected and so never predicted, must not stall its region forever).
        """
        now = time.monotonic()
        wait_s = self.settings.handoff_wait_ms / 1000.0
        blocked: dict[str, int] = {}
        self.held_for_another_worker = False
        while True:
            kept = [it for it in items if it.step < blocked.get(it.region, 1 << 62)]
            in_batch = {(it.region, it.step) for it in kept}
            checks = [
                (it, h)
                for it in kept
                for h in self.halo(it.region)
                if h != it.region and (h, it.step - 1) not in in_batch
            ]
            if not checks:
                break
            # per check, in one round trip: the neighbour's committed step, whether it has data at n - 1,
            # and, for another worker's neighbour, whether it had data at n - 2 and its predictions then
            pipe = self.client.pipeline(transaction=False)
            for it, h in checks:
                p = keys.partition_of(h, self.settings.partitions)
                pipe.zscore(keys.region_index(p), h)
                pipe.exists(keys.step_mark(p, h, it.step - 1))
                if p not in self.owned:
                    pipe.exists(keys.step_mark(p, h, it.step - HORIZON_STEPS))
                    pipe.exists(keys.region_pred(p, h, it.step - HORIZON_STEPS))
            replies = iter(pipe.execute())
            changed = False
            for it, h in checks:
                committed, has_data = next(replies), next(replies)
                predicted = True
                foreign = not self._owns(h)
                if foreign:
                    had_data, stored = next(replies), next(replies)
                    predicted = bool(stored) or not had_data
                if ((committed is not None and int(committed) >= it.step - 1) or not has_data) and predicted:
                    continue
                since = self.held_since.setdefault((it.region, it.step), now)
                if now - since >= wait_s:
                    continue
                self.held_for_another_worker |= foreign
                if it.step < blocked.get(it.region, 1 << 62):
                    blocked[it.region] = it.step
                    changed = True
            if not changed:
                break
        # counted once per region step held, however many polls it waits (one every POLL_NAP_S)
        held = {(it.region, it.step) for it in items if it.step >= blocked.get(it.region, 1 << 62)}
        self.stats.add("held_steps", len(held - self.held_counted))
        self.held_counted |= held
        for it in kept:
            self.held_since.pop((it.region, it.step), None)
            self.held_counted.discard((it.region, it.step))
        return kept

    def process(self, items: list[Item]) -> None:
        started = time.perf_counter()
        self._refresh_active()
        items = self._hold_back(items)
        if self.held_for_another_worker and self.pending:
            # the other worker may be holding a step back for this one's predictions, as this one
            # waits for its (each for the other's predictions of n - 2, `_hold_back`): make them;
            # a step held for this worker's own regions leaves the deferral alone
            self._predict_pending()
        if not items:
            time.sleep(POLL_NAP_S)
            return
        self._batch += 1
        regions = sorted({(it.partition, it.region) for it in items})
        states = self._load_states(regions)
        now_ms = self.now_ms()
        max_lag_ms = self.settings.worker_max_lag_s * 1000.0
        for it in items:
            committed = states[it.region].step
            it.detect = it.step > committed
            too_late = bool(max_lag_ms) and now_ms - it.first_ms > max_lag_ms
            if not it.detect:
                self.stats.add("late_steps")
                # a late entry: its tile steps may have new reports (past samples)
                for tile in self.halo(it.region):
                    self.final.discard((tile, it.step))
                # a redelivered step (a crash before XACK) that is too late now: not fused and
                # predicted by the new owner under the overload that made it late
                it.shed = too_late
            elif too_late:
                it.shed = True
                self.stats.add("shed_steps")
            elif now_ms - it.first_ms > self.settings.obs_ttl_s * 1000.0:
                self.stats.add("expired_steps")  # its raw observations had expired: it is seen empty
        # one wave per step, all regions together: a target crossing tiles is handed over in step order
        by_step: dict[int, list[Item]] = defaultdict(list)
        for it in sorted(items, key=lambda i: (i.step, i.region)):
            by_step[it.step].append(it)
        for step in sorted(by_step):
            self._wave(by_step[step], states)
        if self.settings.worker_fault_pause_s > 0:
            log(f"{self.name}: fault pause {self.settings.worker_fault_pause_s} s before XACK")
            time.sleep(self.settings.worker_fault_pause_s)
        acks: dict[int, list[bytes]] = defaultdict(list)
        for it in items:
            slot = self.buffer.get((it.partition, it.region), {})
            entry = slot.pop(it.step, None)
            if entry is not None:
                acks[it.partition].extend(entry.ids)
            self.committed[it.region] = states[it.region].step
        self.stats.add("batches")
        self.stats.add("region_steps", len(items))
        self.stats.observe("batch_seconds", time.perf_counter() - started, LATENCY_BUCKETS_S)
        if self.pending and self.pending[-1].batch == self._batch:
            self.pending[-1].acks = dict(acks)  # acknowledged once its predictions are stored
        else:
            self._acknowledge(self.client.pipeline(transaction=False), acks)
        for key in [k for k, slot in self.buffer.items() if not slot]:
            del self.buffer[key]
        self._prune(items)

    def _acknowledge(self, pipe: Any, acks: dict[int, list[bytes]]) -> None:
        """XACK a batch's due entries, with the batch's counts, in one round trip (a crash before it
        leaves the entries pending and the counts unsent: both are redone with the redelivery)."""
        for partition, ids in acks.items():
            pipe.xack(keys.due_stream(partition), keys.GROUP, *ids)
        self.stats.queue(pipe)
        pipe.execute()

    def _load_states(self, regions: list[tuple[int, str]]) -> dict[str, RegionState]:
        pipe = self.client.pipeline(transaction=False)
        for partition, region in regions:
            pipe.hmget(keys.region_state(partition, region), ["step", "blob"])
        states: dict[str, RegionState] = {}
        for (_partition, region), (step, blob) in zip(regions, pipe.execute(), strict=True):
            if blob is None:
                states[region] = RegionState.empty(self.detector)
            else:
                states[region] = self._state_from_blob(region, int(step), blob)
        return states

    def _state_from_blob(self, region: str, step: int, blob: bytes) -> RegionState:
        try:
            state, meta = RegionState.from_blob(step, blob, self.detector)
        except UnreadableBlob as exc:
            # restarted at zero at the stored step (the commit compares steps, so it goes on from
            # there): raising would leave the entry pending, and every worker taking the partition
            # over would stop on it in turn
            self.stats.add("states_unreadable")
            if region not in self.restarted_regions:
                self.restarted_regions.add(region)
                log(f"{self.name}: region {region}'s committed state is unreadable ({exc}): "
                    "restarted at zero")
            state = RegionState.empty(self.detector)
            state.step = step
            return state
        if meta["restarted"]:
            self.stats.add("states_restarted")
            if region not in self.restarted_regions:  # once per region: a rolling update flips them all
                self.restarted_regions.add(region)
                log(f"{self.name}: region {region}'s statistics were summed under another calibration "
                    f"({meta.get('detector')}, b = {meta.get('threshold')}): restarted at zero")
        return state

    def _decoded(self, decode: Callable[[bytes], Any], blob: bytes, instead: Any) -> Any:
        """decode(blob), or `instead` (counted) for an unreadable blob: a lost heading chain or one
        step's predictions, where raising would stop every worker that takes the partition over."""
        try:
            return decode(blob)
        except UnreadableBlob:
            self.stats.add("blobs_unreadable")
            return instead

    def _load_tracks(self, regions: list[str], tracks: dict[str, TrackState]) -> None:
        """The track states of `regions` not in `tracks` yet (`_predict_pending` writes them back)."""
        missing = [r for r in dict.fromkeys(regions) if r not in tracks]
        if not missing:
            return
        pipe = self.client.pipeline(transaction=False)
        for r in missing:
            pipe.get(keys.region_track(keys.partition_of(r, self.settings.partitions), r))
        for r, blob in zip(missing, pipe.execute(), strict=True):
            empty = TrackState.empty()
            tracks[r] = empty if blob is None else self._decoded(TrackState.from_blob, blob, empty)

    def _load_halo_states(self, region: str, states: dict[str, RegionState]) -> None:
        """Committed states of the active halo regions not loaded yet (for targets crossing tiles)."""
        missing = [r for r in self.halo(region) if r not in states]
        if not missing:
            return
        loaded = self._load_states([(keys.partition_of(r, self.settings.partitions), r) for r in missing])
        for r, state in loaded.items():
            state.step = -2  # loaded for reading only: never committed by this batch
            states[r] = state

    # ------------------------------------------------------------------------------ obs windows

    def _refresh_obs(self, wave: list[Item]) -> None:
        """LRANGE whatever is new for every (halo tile, sample) the wave's region steps need."""
        wanted: dict[tuple[str, int], None] = {}
        for it in wave:
            newest = it.step
            for tile in self.halo(it.region):
                for s in range(it.step - HIST + 1, it.step + 1):
                    key = (tile, s)
                    if key in self.final and key in self.tiles:
                        continue
                    wanted[key] = None
                    if s < newest - FRESH_STEPS:
                        self.final.add(key)
        if not wanted:
            return
        pipe = self.client.pipeline(transaction=False)
        order = list(wanted)
        for tile, s in order:
            cached = self.tiles.get((tile, s))
            start = cached.n_chunks if cached else 0
            pipe.lrange(keys.obs_list(keys.partition_of(tile, self.settings.partitions), tile, s), start, -1)
        for (tile, s), chunks in zip(order, pipe.execute(), strict=True):
            cached = self.tiles.get((tile, s))
            if not chunks:
                if cached is None:
                    self.tiles[(tile, s)] = TileStep()
                continue
            v, o, lon, lat, own = parse_chunks(chunks, self.interner)
            if cached is None or cached.n_chunks == 0:
                self.tiles[(tile, s)] = TileStep(len(chunks), v, o, lon, lat, own)
            else:
                self.tiles[(tile, s)] = TileStep(
                    cached.n_chunks + len(chunks),
                    np.concatenate([cached.vehicle, v]),
                    np.concatenate([cached.observer, o]),
                    np.concatenate([cached.lon, lon]),
                    np.concatenate([cached.lat, lat]),
                    np.concatenate([cached.own, own]),
                )

    def fused_at(self, region: str, step: int) -> tuple[FusedStep, np.ndarray]:
        """(fused reports of the region's halo at a step, their lon/lat [V, 2]); positions in metres."""
        tiles = [(t, self.tiles.get((t, step))) for t in self.halo(region)]
        tiles = [(t, ts) for t, ts in tiles if ts is not None and ts.n_chunks > 0]
        version = tuple((t, ts.n_chunks) for t, ts in tiles)
        cached = self.fused.get((region, step))
        if cached is not None and cached[0] == version:
            return cached[1], cached[2]
        if not tiles:
            result = (empty_step(), np.zeros((0, 2)))
        else:
            frame = self.frame(region)
            v = np.concatenate([ts.vehicle for _, ts in tiles])
            o = np.concatenate([ts.observer for _, ts in tiles])
            lon = np.concatenate([ts.lon for _, ts in tiles])
            lat = np.concatenate([ts.lat for _, ts in tiles])
            own = np.concatenate([ts.own for _, ts in tiles])
            near = frame.near(lon, lat, keys.HALO_MARGIN_M)
            lon = frame.unwrap_lon(lon)
            # fuse in degrees (the local frame is affine in lon/lat, so the mean commutes), then convert
            gate_m = self.settings.fusion_gate_m
            f = fuse_step(v[near], o[near], lon[near], lat[near], own[near],
                          gate=frame.degrees_of_m(gate_m) if gate_m > 0 else None)
            lonlat = np.stack([wrap_lon(f.x_m), f.y_m], axis=-1)
            xy = frame.to_m(f.x_m, f.y_m)
            fused = FusedStep(f.vehicle, xy[:, 0].copy(), xy[:, 1].copy(), f.is_cav, f.n_reports)
            result = (fused, lonlat)
        self.fused[(region, step)] = (version, *result)
        return result

    def tracks_at(self, region: str, step: int) -> tuple[FusedStep, np.ndarray, np.ndarray, np.ndarray]:
        """Every vehicle seen in the halo at `step`: (fused at step, lon/lat, tracks [M, 31, 2], valid)."""
        now, lonlat = self.fused_at(region, step)
        steps = [now if s == step else self.fused_at(region, s)[0] for s in range(step - HIST + 1, step + 1)]
        xy, valid = tracks_of(now.vehicle, steps)
        return now, lonlat, xy, valid

    # ----------------------------------------------------------------------------------- waves

    def _pred_blob(self, region: str, step: int) -> PredBlob | None:
        key = (region, step)
        if key not in self.preds:
            p = keys.partition_of(region, self.settings.partitions)
            blob = self.client.get(keys.region_pred(p, region, step))
            self.preds[key] = None if blob is None else self._decoded(PredBlob.from_blob, blob, None)
        return self.preds[key]

    def _prefetch_preds(self, wave: list[Item]) -> None:
        wanted = []
        for it in wave:
            for r in self.halo(it.region):
                key = (r, it.step - HORIZON_STEPS)
                if key not in self.preds or (self.preds[key] is None and not self._owns(r)):
                    wanted.append(key)  # another worker's, absent before: it may have stored it since
        if not wanted:
            return
        pipe = self.client.pipeline(transaction=False)
        for r, s in wanted:
            pipe.get(keys.region_pred(keys.partition_of(r, self.settings.partitions), r, s))
        for key, blob in zip(wanted, pipe.execute(), strict=True):
            self.preds[key] = None if blob is None else self._decoded(PredBlob.from_blob, blob, None)

    def _wave(self, wave: list[Item], states: dict[str, RegionState]) -> None:
        for it in wave:
            if it.detect and it.step <= states[it.region].step:
                # decided elsewhere: an earlier commit of this batch for the region was refused and
                # its state reloaded at a later step another worker committed (`_commit_wave`); detected
                # again on that state, this step would count twice and move the region back
                it.detect = False
                self.stats.add("late_steps")
        if any(w.step <= wave[0].step - HORIZON_STEPS for w in self.pending):
            self._predict_pending()  # this wave's detector reads those predictions
        live = [it for it in wave if not it.shed]
        self._refresh_obs(live)
        self._prefetch_preds(live)
        alarms: dict[str, list[dict[str, Any]]] = defaultdict(list)
        snapshots: dict[
            tuple[str, int], tuple[FusedStep, np.ndarray, np.ndarray, np.ndarray, np.ndarray]
        ] = {}
        # (a shed step is committed below as it stands: its step is decided, nothing detected)
        live_tracks = [(it, self.tracks_at(it.region, it.step)) for it in live]
        if live_tracks:
            # glitches out of every track of the wave in one call (numpy's per-call cost): the
            # detector skips what they touch, the predictions take the tracks without them
            plausible = windows.plausible_samples(np.concatenate([tr[2] for _, tr in live_tracks]),
                                                  np.concatenate([tr[3] for _, tr in live_tracks]))
            cuts = np.cumsum([len(tr[3]) for _, tr in live_tracks])[:-1]
            for (it, (fused, lonlat, xy, seen)), valid in zip(live_tracks, np.split(plausible, cuts),
                                                              strict=True):
                owned = ~fused.is_cav & self.frame(it.region).owns(lonlat[:, 0], lonlat[:, 1])
                rows = np.flatnonzero(owned)
                snapshots[(it.region, it.step)] = (fused, lonlat, xy, valid, rows)
                if it.detect and rows.size:
                    # a prediction whose t0 sample was a glitch (a spike, or before a track restart),
                    # or a Z that restarts its track (a jump): the error would be the glitch's, not
                    # the driver's
                    glitched = (seen[rows, -1 - HORIZON_STEPS] & ~valid[rows, -1 - HORIZON_STEPS]) | (
                        seen[rows, :-1].any(axis=-1) & ~valid[rows, :-1].any(axis=-1))
                    alarms[it.region].extend(self._detect(it, fused, lonlat, rows, states, glitched))
        self._commit_wave(wave, states, alarms)
        self._defer_predictions(wave, snapshots, states)

    def _adopt(self, region: str, names: list[str], step: int, states: dict[str, RegionState]) -> None:
        """Bring the freshest detector state of targets new to `region` (crossing from a halo tile)
        into it (their track rows follow when the wave predicts: `_adopt_tracks`)."""
        own = states[region]
        stale = [n for n in names if own.index.get(n) is None or own.last_step[own.index[n]] < step - 1]
        if not stale:
            return
        self._load_halo_states(region, states)
        for other in self.halo(region):
            if other == region:
                continue
            st = states.get(other)
            if st is None or not st.ids:
                continue
            take = fresher_rows(stale, own.index, own.last_step, st.index, st.last_step, step)
            if take:
                self._merge_rows(own, st, take)

    @staticmethod
    def _merge_rows(own: RegionState, src: RegionState, take: list[tuple[str, int]]) -> None:
        names = [n for n, _ in take]
        idx = np.asarray([j for _, j in take], dtype=np.int64)
        taken = set(names)
        keep = np.asarray([i for i, n in enumerate(own.ids) if n not in taken], dtype=np.int64)
        own.det = state_concat([state_take(own.det, keep), state_take(src.det, idx)])
        own.ids = [own.ids[i] for i in keep] + names
        own.last_step = np.concatenate([own.last_step[keep], src.last_step[idx]])
        own.first_step = np.concatenate([own.first_step[keep], src.first_step[idx]])
        own.last_alarm = np.concatenate([own.last_alarm[keep], src.last_alarm[idx]])
        own.z_lon = np.concatenate([own.z_lon[keep], src.z_lon[idx]])
        own.z_lat = np.concatenate([own.z_lat[keep], src.z_lat[idx]])
        own.index = {n: i for i, n in enumerate(own.ids)}

    def _detect(
        self,
        it: Item,
        fused: FusedStep,
        lonlat: np.ndarray,
        rows: np.ndarray,
        states: dict[str, RegionState],
        glitched: np.ndarray,
    ) -> list[dict[str, Any]]:
        names = self.interner.names_of(fused.vehicle[rows])
        self._adopt(it.region, names, it.step, states)
        st = states[it.region]
        # append rows for targets never seen before
        new = [n for n in names if n not in st.index]
        if new:
            k = len(new)
            st.det = state_concat([st.det, self.detector.init(k)])
            st.ids = st.ids + new
            st.last_step = np.concatenate([st.last_step, np.full(k, -1, np.int64)])
            st.first_step = np.concatenate([st.first_step, np.full(k, it.step, np.int64)])
            st.last_alarm = np.concatenate([st.last_alarm, np.full(k, -1, np.int64)])
            st.z_lon = np.concatenate([st.z_lon, np.zeros(k)])
            st.z_lat = np.concatenate([st.z_lat, np.zeros(k)])
            st.index = {n: i for i, n in enumerate(st.ids)}
        idx = np.asarray([st.index[n] for n in names], dtype=np.int64)
        # the prediction made at n - 2 (by this region, or by the halo region that owned the target
        # then), scored in the frame it was made in: its heading and its metres are that region's,
        # whose east scale differs from this one's across a latitude border (0.2 m at 87 deg, 60 m/s)
        k = len(names)
        errors = np.full(k, np.nan)
        found = np.zeros(k, dtype=bool)
        for r in self.halo(it.region):
            blob = self.preds.get((r, it.step - HORIZON_STEPS))
            if blob is None:
                continue
            get = blob.index.get
            j = np.fromiter((-1 if found[i] else get(name, -1) for i, name in enumerate(names)), np.int64, k)
            hit = np.flatnonzero(j >= 0)
            if hit.size == 0:
                continue
            jj = j[hit]
            frame = self.frame(r)
            origin = frame.to_m(blob.origin_lon[jj], blob.origin_lat[jj])
            if r == it.region:
                z_xy = np.stack([fused.x_m[rows[hit]], fused.y_m[rows[hit]]], axis=-1)
            else:
                z_xy = frame.to_m(lonlat[rows[hit], 0], lonlat[rows[hit], 1])
            errors[hit] = prediction_errors_m(blob.pred[jj], origin, blob.heading[jj], z_xy)
            # Z farther from the prediction's t0 than any vehicle drives in 0.2 s is a glitch (a GPS
            # jump): not scored, as `windows.plausible_samples` keeps it out of the next windows
            moved_m = np.hypot(z_xy[:, 0] - origin[:, 0], z_xy[:, 1] - origin[:, 1])
            errors[hit[moved_m > windows.MAX_PLAUSIBLE_SPEED_MPS * windows.MODEL_STEP_S]] = np.nan
            found[hit] = True
            if found.all():
                break
        errors[glitched] = np.nan
        valid = np.isfinite(errors)
        self.stats.add("errors_implausible", int((found & ~valid).sum()))
        sub = state_take(st.det, idx)
        new_sub, alarm = self.detector.update(sub, errors, valid)
        for name_, arr in new_sub.items():
            st.det[name_][idx] = arr
        st.last_step[idx] = it.step
        st.z_lon[idx] = lonlat[rows, 0]
        st.z_lat[idx] = lonlat[rows, 1]
        # one alarm per episode when asked: an alarm within alarm_episode_gap_s of the target's
        # previous one is counted (its statistic reset, last_alarm_step) but not published
        gap_steps = round(self.settings.alarm_episode_gap_s * STEP_HZ)
        previous = st.last_alarm[idx]
        publish = alarm & ((previous < 0) | (it.step - previous > gap_steps)) if gap_steps > 0 else alarm
        st.last_alarm[idx[alarm]] = it.step
        self.stats.add("errors_counted", int(valid.sum()))
        if gap_steps > 0:
            self.stats.add("alarms_in_episode", int(alarm.sum() - publish.sum()))
        out = []
        stat = new_sub["stat"]
        for i in np.flatnonzero(publish):
            out.append(
                {
                    "target_id": names[i],
                    "step": it.step,
                    "t": round(it.step / STEP_HZ, 1),
                    "lat": float(lonlat[rows[i], 1]),
                    "lon": float(lonlat[rows[i], 0]),
                    "statistic": float(stat[i]),
                    "threshold": float(self.detector.threshold),
                    "detector": self.detector.kind,
                    "predictor": self.settings.predictor,
                    "region": it.region,
                    "obs_ms": it.first_ms,
                }
            )
        return out

    def _commit_wave(
        self, wave: list[Item], states: dict[str, RegionState], alarms: dict[str, list[dict[str, Any]]]
    ) -> None:
        regions: dict[str, Item] = {}
        for it in wave:  # one step per region in a wave
            if it.detect:
                regions[it.region] = it
        if not regions:
            return
        calls: list[ScriptCall] = []
        order = []
        emitted_ms = self.now_ms()
        forget = self.settings.target_forget_steps
        data_ttl_ms = int(self.settings.region_data_ttl_s * 1000)  # of the states and the index
        marks_ttl_ms = int(self.settings.state_ttl_s * 1000)  # outlive the states: never republish
        for region, it in regions.items():
            st = states[region]
            new_step = it.step
            keep = np.flatnonzero(st.last_step >= new_step - forget)
            if keep.size < len(st.ids):
                pruned = RegionState(
                    st.step,
                    [st.ids[i] for i in keep],
                    state_take(st.det, keep),
                    st.last_step[keep],
                    st.first_step[keep],
                    st.last_alarm[keep],
                    st.z_lon[keep],
                    st.z_lat[keep],
                )
                states[region] = st = pruned
            argv: list[Any] = [str(st.step), str(new_step), st.to_blob(self.detector, region), data_ttl_ms,
                               region, str(new_step - forget), self.target_index.ttl_ms(data_ttl_ms)]
            seen = [st.ids[i] for i in np.flatnonzero(st.last_step == new_step)]
            indexed = self.target_index.due(it.partition, region, seen, emitted_ms)
            commit_keys = [keys.region_state(it.partition, region), keys.region_index(it.partition),
                           *(keys.target_region(it.partition, t) for t in indexed)]
            calls.append(ScriptCall(COMMIT_LUA, commit_keys, argv))
            order.append((region, new_step, it.partition, indexed))
        # every committed region step, with its alarms or none: the mark then also keeps a zombie
        # worker (its commit refused) from publishing alarms of a step already decided
        published = [(r, it.step, alarms.get(r, [])) for r, it in regions.items()]
        alarms_ttl_ms = int(self.settings.alarms_ttl_s * 1000)
        argv = [self.settings.alarms_maxlen, marks_ttl_ms, alarms_ttl_ms, len(published)]
        for _region, step, region_alarms in published:
            argv.extend((step, len(region_alarms)))
            for alarm in region_alarms:
                alarm["emitted_ms"] = emitted_ms
                fields: list[Any] = []
                for k_, v_ in alarm.items():
                    fields.extend((k_, v_))
                argv.append(len(fields))
                argv.extend(fields)
        # publish before the commits: a crash between the two leaves the step to redo, its alarms marked
        marks = [keys.published_mark(region) for region, _step, _alarms in published]
        publish = ScriptCall(PUBLISH_LUA, [keys.ALARMS, *marks], argv)
        if any(region_alarms for _r, _s, region_alarms in published):
            # in a round trip of its own: a Redis at its maxmemory could refuse the publication and,
            # memory freed meanwhile (keys expire), accept a commit in the same pipeline, whose
            # alarms would never be published (a committed step is not detected again). Without
            # alarms that costs only the marks, until the region's next publication.
            replies = run_scripts(self.client, [publish]) + run_scripts(self.client, calls)
        else:
            # one pipeline of EVALSHAs (`services.lua`: no SCRIPT EXISTS round trip per commit)
            replies = run_scripts(self.client, [publish, *calls])
        for (_region, _step, region_alarms), ids in zip(published, replies[0], strict=True):
            if ids == 0 or not region_alarms:
                continue  # published before (a redone step): not again
            self.stats.add("alarms", len(region_alarms))
            for alarm in region_alarms:
                self.stats.observe(
                    "obs_to_alarm_seconds", (emitted_ms - alarm["obs_ms"]) / 1000.0, LATENCY_BUCKETS_S
                )
        replies = replies[1:]
        for (region, new_step, partition, indexed), reply in zip(order, replies, strict=True):
            if int(reply) == 1:
                states[region].step = new_step
                self.target_index.wrote(partition, region, indexed, emitted_ms, data_ttl_ms)
            else:
                log(f"{self.name}: region {region} moved on under us; step {new_step} not committed again")
                states[region] = self._reload(region)
        for it in wave:
            if it.detect and not it.shed:  # a shed step's commit is no detection latency
                self.stats.observe(
                    "obs_to_commit_seconds", (emitted_ms - it.first_ms) / 1000.0, LATENCY_BUCKETS_S
                )

    def _reload(self, region: str) -> RegionState:
        """The region's committed state as it is now (after a refused commit); empty if it is gone."""
        p = keys.partition_of(region, self.settings.partitions)
        step, blob = self.client.hmget(keys.region_state(p, region), ["step", "blob"])
        if blob is None:
            return RegionState.empty(self.detector)
        return self._state_from_blob(region, int(step), blob)

    def _defer_predictions(
        self, wave: list[Item], snapshots: dict[tuple[str, int], tuple], states: dict[str, RegionState]
    ) -> None:
        """Queue the wave's predictions (`_predict_pending`), or run them now when not deferring."""
        # which region steps still need a prediction: a step this wave has just committed has none
        # (every worker predicts a step only after committing it, and a step commits once; were one
        # there, recomputing it gives the same); a redelivered step may have one (one round trip asks)
        redelivered = [it for it in wave if not (it.detect and states[it.region].step == it.step)]
        predicted: set[tuple[str, int]] = set()
        if redelivered:
            pipe = self.client.pipeline(transaction=False)
            for it in redelivered:
                pipe.exists(keys.region_pred(it.partition, it.region, it.step))
            predicted = {(it.region, it.step) for it, n in zip(redelivered, pipe.execute(), strict=True) if n}
        todo = [it for it in wave if not it.shed and (it.region, it.step) not in predicted]
        shed = [it for it in wave if it.shed and (it.region, it.step) not in predicted]
        if shed:
            # an empty prediction blob for each shed step: another worker's neighbour holds its steps
            # back until this region's predictions of them exist (`_hold_back`), so without one it
            # waited handoff_wait_ms per step, shed those in turn, and the border never recovered
            pipe = self.client.pipeline(transaction=False)
            empty = PredBlob.empty().to_blob()
            for it in shed:
                pipe.set(keys.region_pred(it.partition, it.region, it.step), empty, nx=True,
                         px=int(self.settings.obs_ttl_s * 1000))
            pipe.execute()
        if todo:
            self.pending.append(PendingWave(wave[0].step, todo, snapshots, self._batch))
        if not self.settings.worker_defer_predictions:
            self._predict_pending()

    def _predict_pending(self, max_targets: int | None = None) -> None:
        """Predict the waiting waves, oldest first (all, or about `max_targets` targets' worth): model
        inputs, ONE predictor call, then in one round trip the first points (`hv:{p}:pred:...`, read
        by the detector two steps later) and the regions' track states, and once they are stored the
        acknowledgement of every batch that has nothing left waiting."""
        waves: list[PendingWave] = []
        n_targets = 0
        while self.pending and (max_targets is None or not waves or n_targets < max_targets):
            waves.append(self.pending.popleft())
            n_targets += sum(int(waves[-1].snapshots[(it.region, it.step)][4].size) for it in waves[-1].items)
        if not waves:
            return
        tracks: dict[str, TrackState] = {}
        self._load_tracks([it.region for w in waves for it in w.items], tracks)
        parts = []
        for w in waves:
            # a wave's regions in one pass (`windows.build_inputs_of_regions`): a wave holds each
            # region once, and a hand-over never takes rows of the step being processed
            # (`fresher_rows`), so a wave's regions do not depend on each other; its waves do (the
            # heading chain), so they go one after another
            regions, chains = [], []
            for it in w.items:
                # the tracks without their glitches (`windows.plausible_samples`, in `_wave`)
                fused, lonlat, xy, valid, rows = w.snapshots[(it.region, it.step)]
                rows = rows[valid[rows, 0]]  # 3 s of history: seen at n - 30 (and at n)
                if rows.size == 0:
                    parts.append((it, fused, rows, None))
                    continue
                names = self.interner.names_of(fused.vehicle[rows])
                self._adopt_tracks(it.region, names, it.step, tracks)
                tr = tracks[it.region]
                idx = track_rows(tr, names)
                previous = tr.heading[idx]
                fallback = np.where(np.isfinite(previous), previous, 0.0)
                regions.append(windows.RegionTracks(xy, valid, rows, fallback))
                chains.append((it, fused, rows, tr, idx, previous))
            built = windows.build_inputs_of_regions(regions, lane_width_m=self.settings.lane_width_m)
            for (it, fused, rows, tr, idx, previous), inputs in zip(chains, built, strict=True):
                parts.append((it, fused, rows, inputs))
                # the chain of headings from motion, as models.dataset's fallback
                tr.heading[idx] = np.where(inputs.heading_from_history, inputs.heading_rad, previous)
                tr.window_step[idx] = np.maximum(tr.window_step[idx], it.step)
        batch = [p for p in parts if p[3] is not None]
        pred = np.zeros((0, 1, 5), dtype=np.float32)
        if batch:
            target_hist = np.concatenate([p[3].target_hist for p in batch])
            nbr_hist = np.concatenate([p[3].nbr_hist for p in batch])
            nbr_mask = np.concatenate([p[3].nbr_mask for p in batch])
            t0 = time.perf_counter()
            pred = np.asarray(self.predictor.predict(target_hist, nbr_hist, nbr_mask))
            self.stats.observe("inference_seconds", time.perf_counter() - t0, LATENCY_BUCKETS_S)
            self.stats.observe("batch_targets", float(len(target_hist)), BATCH_BUCKETS)
            self.stats.add("targets_predicted", len(target_hist))
        pipe = self.client.pipeline(transaction=False)
        offset = 0
        ttl_ms = int(self.settings.obs_ttl_s * 1000)
        partition_of: dict[str, int] = {}
        newest: dict[str, int] = {}  # region -> its newest step predicted here
        for it, fused, rows, inputs in parts:
            if inputs is None:
                blob = PredBlob.empty()
            else:
                k = len(rows)
                first = pred[offset : offset + k, 0, :].astype(np.float32)
                offset += k
                frame = self.frame(it.region)
                o_lon, o_lat = frame.to_lonlat(inputs.origin_xy)
                blob = PredBlob(
                    self.interner.names_of(fused.vehicle[rows]),
                    np.asarray(o_lon),
                    np.asarray(o_lat),
                    inputs.heading_rad,
                    first,
                )
                # the latest first point, in the world, for GET /v1/targets/{id}
                wx, wy = from_target_frame(
                    first[:, 0].astype(np.float64),
                    first[:, 1].astype(np.float64),
                    inputs.origin_xy[:, 0],
                    inputs.origin_xy[:, 1],
                    inputs.heading_rad,
                )
                p_lon, p_lat = frame.to_lonlat(np.stack([wx, wy], axis=-1))
                tr = tracks[it.region]
                idx = track_rows(tr, blob.ids)
                tr.pred[idx] = np.column_stack([p_lon, p_lat, first[:, 2], first[:, 3], first[:, 4]])
            self.preds[(it.region, it.step)] = blob
            pipe.set(keys.region_pred(it.partition, it.region, it.step), blob.to_blob(), px=ttl_ms)
            partition_of[it.region] = it.partition
            newest[it.region] = max(it.step, newest.get(it.region, it.step))
        forget = self.settings.target_forget_steps
        for region, step in newest.items():
            tr = tracks[region]
            keep = np.flatnonzero(tr.window_step >= step - forget)
            if keep.size < len(tr.ids):
                tr = TrackState(
                    [tr.ids[i] for i in keep], tr.heading[keep], tr.window_step[keep], tr.pred[keep]
                )
            pipe.set(
                keys.region_track(partition_of[region], region), tr.to_blob(),
                px=int(self.settings.region_data_ttl_s * 1000),
            )
        # raises if Redis refused any of them: then nothing is acknowledged (the entries stay pending
        # and are redone). Not one pipeline with the XACKs: out of memory Redis refuses a SET but
        # not an XACK, which would acknowledge entries whose predictions were never stored.
        pipe.execute()
        acks: dict[int, list[bytes]] = defaultdict(list)
        for w in waves:
            for partition, ids in w.acks.items():
                acks[partition].extend(ids)
        if acks:
            self._acknowledge(self.client.pipeline(transaction=False), acks)

    def _adopt_tracks(self, region: str, names: list[str], step: int, tracks: dict[str, TrackState]) -> None:
        """Bring the freshest track rows (heading chain) of targets not predicted in `region` at the
        step before (crossing from a halo tile) into it."""
        tr = tracks[region]
        index, window_step = tr.index, tr.window_step
        stale = [n for n in names if (i := index.get(n)) is None or window_step[i] < step - 1]
        if not stale:
            return
        halo = [r for r in self.halo(region) if r != region]
        self._load_tracks(halo, tracks)
        for other in halo:
            adopt_fresher_rows(tr, tracks[other], stale, step)

    def _prune(self, items: list[Item]) -> None:
        """Cut the caches back to what the next waves read. The raw reports and fused steps go once per
        `PRUNE_EVERY_STEPS` (a scan of their keys per wave would cost more than the rest of it), so none
        is kept in memory more than `raw_cache_steps()` behind the newest step processed (privacy by
        design: far less than their obs_ttl_s in Redis; a cut by the caches' size had let a busy worker
        keep them for ~110 s)."""
        newest = max(it.step for it in items)
        horizon = newest - HIST - FRESH_STEPS - 5
        if newest - self._pruned_step >= PRUNE_EVERY_STEPS:
            self._pruned_step = newest
            for key in [k for k in self.tiles if k[1] < horizon]:
                del self.tiles[key]
                self.final.discard(key)
            for key in [k for k in self.fused if k[1] < horizon]:
                del self.fused[key]
        for key in [k for k in self.preds if k[1] < newest - 2 * HORIZON_STEPS - 2]:
            del self.preds[key]
        if len(self.committed) > 2 * len(self.active) + 64:  # per-region maps of regions gone quiet
            keep = self.active | {region for _p, region in self.buffer}
            for table in (self.committed, self.frames, self.neighbours):
                for region in [r for r in table if r not in keep]:
                    del table[region]
        if self._interner_from_step is None:
            self._interner_from_step = newest
        # the ids of vehicles gone stay no longer than the forget window (privacy by design: the
        # region states forget them then), and the table's size stays bounded on a busy worker
        if (newest - self._interner_from_step > self.settings.target_forget_steps
                or len(self.interner.names) > INTERNER_MAX_IDS):
            self._compact_interner()
            if len(self.interner.names) > INTERNER_MAX_IDS:
                self._reset_interner()
            self._interner_from_step = newest

    @staticmethod
    def raw_cache_steps() -> int:
        """How far behind the newest step processed a cached raw report or fused step can be (steps)."""
        return HIST + FRESH_STEPS + 5 + PRUNE_EVERY_STEPS

    def _forget_raw(self) -> None:
        """Drop the raw reports, fused steps, predictions and vehicle ids cached from Redis: idle past
        obs_ttl_s, their copies there have expired by now (privacy by design: no position kept in a
        worker's memory longer than in Redis; `_prune` only runs while there is work); after a Redis
        restart that lost its data, they are of a past that is gone."""
        if self.tiles or self.fused or self.preds or self.interner.names:
            self.preds.clear()
            self._reset_interner()

    def _compact_interner(self) -> None:
        """Keep in the interner only the ids the caches use, their codes remapped where they are held
        (the raw tiles, the fused steps; the waiting predictions' snapshots are made first): the ids
        of vehicles gone leave the worker's memory, and nothing has to be read from Redis again."""
        self._predict_pending()
        held = [a for ts in self.tiles.values() for a in (ts.vehicle, ts.observer)]
        held += [fused.vehicle for _version, fused, _lonlat in self.fused.values()]
        in_use = np.concatenate(held) if held else np.zeros(0, np.int64)
        self.interner, table = self.interner.compacted(in_use)
        for key, ts in self.tiles.items():
            self.tiles[key] = replace(ts, vehicle=table[ts.vehicle], observer=table[ts.observer])
        for key, (version, fused, lonlat) in self.fused.items():
            self.fused[key] = (version, replace(fused, vehicle=table[fused.vehicle]), lonlat)
        self.interner_resets += 1

    def _reset_interner(self) -> None:
        """A fresh vehicle-id interner, once no code of the old one is in use: the waiting predictions'
        snapshots hold codes (they are made first), and the raw tiles and fused steps cached (dropped:
        read again from Redis when a wave needs them)."""
        self._predict_pending()
        self.interner = Interner()
        self._interner_from_step = None  # (the newest step at the next `_prune`)
        self.tiles.clear()
        self.fused.clear()
        self.final.clear()
        self.interner_resets += 1


# ------------------------------------------------------------------------------------------ entry


def run(settings: Settings, name: str | None = None, models: tuple[Any, Detector] | None = None) -> int:
    worker = Worker(settings, name, models=models)
    heap.freeze_startup_heap()  # the models and modules out of the collector's full scans

    def stop(signum: int, _frame: Any) -> None:
        log(f"{worker.name}: signal {signum}, stopping after the current batch")
        worker.stop_event.set()

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    worker.run()
    return 0
