"""Operations: GET /healthz (the process is up), /readyz (Redis reachable and not over maxmemory, models
loaded), /metrics."""

from __future__ import annotations

import asyncio
import contextlib
from typing import Any

import redis
from fastapi import APIRouter, Request, Response
from fastapi.responses import JSONResponse
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from pydantic import ValidationError
from redis.asyncio.cluster import RedisCluster as AsyncRedisCluster
from redis.exceptions import RedisClusterException

from api.deps import RedisDep, SettingsDep, StoreDep, SubscriberToken
from api.routers.alarms import id_tuple
from api.schemas import Health, Readiness, ServiceStatus, Serving, WorkerConfig
from services import keys
from services.deployment import PROCESS_FIELDS, DeploymentConflict, config_differences, read_configs
from services.redis_client import info_per_server, time_ms
from services.settings import Settings

router = APIRouter(tags=["ops"])


@router.get("/healthz", response_model=Health, summary="the API process is up")
async def healthz() -> Health:
    return Health(status="ok")


# the scripts use PEXPIRE ... NX, XTRIM MINID and XAUTOCLAIM's deleted-entries reply
MIN_REDIS_VERSION = (7, 0)
METRICS_REDIS_TIMEOUT_S = 2.0  # the Redis-held part of a scrape, at most (Prometheus' default timeout: 10 s)


def redis_version(info: dict) -> tuple[int, ...]:
    """(major, minor) from an `INFO server` reply (a cluster client's may be keyed by node: the oldest)."""
    return min(tuple(int(part) for part in str(node["redis_version"]).split(".")[:2])
               for node in info_per_server(info, "redis_version"))


def memory_full(info: dict) -> str | None:
    """Why Redis refuses writes now, from an `INFO memory` reply (a cluster client's may be keyed by
    node: any node over), or None. Redis refuses a write (OutOfMemoryError) once `used_memory` less
    `mem_not_counted_for_evict` (replica and AOF buffers) exceeds `maxmemory` and eviction freed
    nothing: the service requires maxmemory-policy noeviction, under which that is the rule exactly.
    Read, not probed with a write: no key to name, nothing written per check, every node of a cluster
    seen in one call (a probe key lands on one slot's node)."""
    for node in info_per_server(info, "used_memory"):
        maxmemory = int(node.get("maxmemory") or 0)
        used = int(node["used_memory"]) - int(node.get("mem_not_counted_for_evict") or 0)
        if maxmemory and used > maxmemory:
            policy = node.get("maxmemory_policy", "?")
            return (f"redis full: {used / 2**20:.1f} MiB used over maxmemory {maxmemory / 2**20:.1f} MiB "
                    f"(policy {policy}), writes refused")
    return None


async def memory_info(client: Any) -> dict:
    """`INFO memory` of the server, or of every primary of a cluster (each holds slots to write)."""
    if isinstance(client, AsyncRedisCluster):
        return await client.info("memory", target_nodes=AsyncRedisCluster.PRIMARIES)
    return await client.info("memory")


@router.get(
    "/readyz",
    response_model=Readiness,
    responses={503: {"model": Readiness}},
    summary="ready to serve: Redis reachable and accepting writes (not over maxmemory), the live workers "
    "on this API's layout (`services.deployment`), the configured models load",
)
async def readyz(request: Request, client: RedisDep) -> JSONResponse:
    try:
        version = redis_version(await client.info("server"))
        redis_ok = version >= MIN_REDIS_VERSION
        redis_detail = f"redis {'.'.join(map(str, version))}" + (
            "" if redis_ok else f": {'.'.join(map(str, MIN_REDIS_VERSION))} or newer needed")
        full = memory_full(await memory_info(client))
        if full:  # reachable, but every share would be answered 503 (OutOfMemoryError)
            redis_ok, redis_detail = False, f"{redis_detail}; {full}"
    except Exception as exc:  # unreachable, auth, timeout: all mean "not ready"
        redis_ok, redis_detail = False, f"redis unreachable: {type(exc).__name__}"
    layout_ok = False  # this API runs the workers' layout, or none is alive (`services.deployment`)
    if redis_ok:
        layout = request.app.state.store.layout
        try:
            await layout.refresh()
        except Exception as exc:  # as above: any failure to ask means "not ready"
            redis_ok, redis_detail = False, f"{redis_detail}; layout unknown: {type(exc).__name__}"
        else:
            layout_ok = layout.conflict is None
            if not layout_ok:
                redis_detail = f"{redis_detail}; {layout.conflict}"
    models_ok, models_detail = request.app.state.models
    ready = redis_ok and layout_ok and models_ok
    body = Readiness(ready=ready, redis=redis_ok, models=models_ok, detail=f"{redis_detail}; {models_detail}")
    return JSONResponse(body.model_dump(), status_code=200 if ready else 503)


def _text(value: bytes | str) -> str:
    return value.decode() if isinstance(value, bytes) else value


async def _oldest_work_age_s(client: Any, delivered: dict[int, bytes | str | None]) -> dict[int, float]:
    """Per partition, how long ago the oldest due entry not yet acknowledged was added (0: none): the
    worker's lag in time, which the entry counts do not give (the ids are the server's ms clock).
    `delivered` maps a partition to its group's last-delivered id, or None where the stream has no
    consumer group yet: no worker read it, so its oldest entry is the oldest waiting."""
    if not delivered:
        return {}
    now_ms = await time_ms(client)
    pipe = client.pipeline(transaction=False)
    for p, last in delivered.items():
        stream = keys.due_stream(p)
        if last is None:  # no group: every entry waits, the first the longest
            pipe.xrange(stream, min="-", max="+", count=1)
        else:
            pipe.xpending(stream, keys.GROUP)  # the oldest delivered, not acknowledged
            pipe.xrange(stream, min=f"({_text(last)}", max="+", count=1)  # the oldest not delivered yet
    replies = iter(await pipe.execute(raise_on_error=False))
    ages: dict[int, float] = {}
    for p, last in delivered.items():
        pending = None if last is None else next(replies)
        waiting = next(replies)
        oldest = []
        if pending is not None and not isinstance(pending, Exception) and pending.get("pending"):
            oldest.append(id_tuple(_text(pending["min"]))[0])  # an entry's id: its server ms
        if not isinstance(waiting, Exception) and waiting:
            oldest.append(id_tuple(_text(waiting[0][0]))[0])
        ages[p] = max(0.0, (now_ms - min(oldest)) / 1000.0) if oldest else 0.0
    return ages


async def redis_snapshot(client: Any, partitions: int, lease_ttl_ms: int) -> dict[str, Any]:
    """The Redis-held figures. `streams` maps a partition to (entries not delivered, delivered and
    not acknowledged); a due stream without the consumer group (no worker read it yet: a first
    deploy, a flushed or restarted Redis while no worker runs) counts all its entries as not
    delivered, since the workers create the group at id 0 and read every entry it holds."""
    pipe = client.pipeline(transaction=False)
    for p in range(partitions):
        pipe.xinfo_groups(keys.due_stream(p))
        pipe.xlen(keys.due_stream(p))
    pipe.xlen(keys.ALARMS)
    now_ms = await time_ms(client)  # the workers' heartbeats are by Redis's clock, not this host's
    pipe.zrangebyscore(keys.WORKERS, now_ms - lease_ttl_ms, "+inf")
    pipe.hgetall(keys.STATS)
    pipe.hgetall(keys.WORKER_CONFIGS)
    replies = await pipe.execute(raise_on_error=False)
    streams: dict[int, tuple[float, float]] = {}
    delivered: dict[int, bytes | str | None] = {}
    for p in range(partitions):
        groups, length = replies[2 * p], replies[2 * p + 1]
        if isinstance(groups, Exception):
            continue  # no stream yet
        group = next((g for g in groups if _text(g["name"]) == keys.GROUP), None)
        if group is not None:
            streams[p] = (float(group.get("lag") or 0), float(group.get("pending") or 0))
            delivered[p] = group["last-delivered-id"]
        elif not isinstance(length, Exception):
            streams[p] = (float(length), 0.0)
            delivered[p] = None
    alarm_len, alive, stats, configs = replies[2 * partitions:]
    alive = [] if isinstance(alive, Exception) else sorted(_text(name) for name in alive)
    configs = {} if isinstance(configs, Exception) else read_configs(configs)
    full = memory_full(await memory_info(client))  # not in the pipeline: a keyless command
    return {
        "redis_full": full is not None,
        "streams": streams,
        "oldest_age_s": await _oldest_work_age_s(client, delivered),
        "alarm_stream_length": 0 if isinstance(alarm_len, Exception) else int(alarm_len),
        "workers_alive": len(alive),
        "worker_configs": {name: configs[name] for name in alive if name in configs},
        "stats": {} if isinstance(stats, Exception) else {k.decode(): float(v) for k, v in stats.items()},
    }


async def _bounded_snapshot(client: Any, settings: Settings) -> dict[str, Any] | None:
    """The Redis-held figures, or None when Redis is down or does not answer within
    `METRICS_REDIS_TIMEOUT_S` (a frozen Redis held a request as long as it was frozen)."""
    try:
        return await asyncio.wait_for(
            redis_snapshot(client, settings.partitions, settings.lease_ttl_ms), METRICS_REDIS_TIMEOUT_S)
    except (redis.RedisError, RedisClusterException, OSError, TimeoutError):
        return None  # not anything else: a bug here must not read as "Redis down" for ever


def _worker_list(configs: dict[str, dict[str, Any]]) -> list[WorkerConfig]:
    """The live workers' configurations; one a worker of another version wrote, unlike this schema,
    is left out rather than failing the status."""
    out = []
    for name, config in configs.items():
        settings = {k: v for k, v in config.items() if k not in PROCESS_FIELDS}
        try:
            out.append(WorkerConfig(name=name, joined_ms=config.get("joined_ms", 0), config=settings))
        except (ValidationError, TypeError):
            continue
    return out


@router.get(
    "/v1/status",
    response_model=ServiceStatus,
    responses={401: {"description": "no bearer token"}, 403: {"description": "not a subscriber token"}},
    summary="whether alarms are timely: Redis (and whether it is full), live workers, the workers' lag and "
    "backlog",
)
async def service_status(_token: SubscriberToken, client: RedisDep, settings: SettingsDep,
                         store: StoreDep) -> ServiceStatus:
    snap = await _bounded_snapshot(client, settings)
    configs = (snap or {}).get("worker_configs", {})
    workers = _worker_list(configs)
    models = {"scenario": settings.scenario, "predictor": settings.predictor, "detector": settings.detector,
              "lane_width_m": settings.lane_width_m}
    served = {tuple(w.config.get(k) for k in models) for w in workers}
    if len(served) == 1:  # what the live workers really run, where they agree (a worker decides them)
        models = dict(zip(models, served.pop(), strict=True))
    serving = Serving(
        **models, max_clock_skew_s=settings.max_clock_skew_s,
        max_clock_ahead_s=min(settings.max_clock_skew_s, settings.max_clock_ahead_s),
        t_grid_tolerance_s=settings.t_grid_tolerance_s,
    )
    if snap is None:
        return ServiceStatus(redis=False, redis_full=False, workers_alive=0, lag_s=0.0, backlog=0,
                             shed_steps=0, expired_steps=0, alarms_retained=0, serving=serving)
    # a read when one is due; the verdict is its `conflict` (the last known one if Redis fails it)
    with contextlib.suppress(DeploymentConflict, redis.RedisError, RedisClusterException, OSError,
                             TimeoutError):
        await asyncio.wait_for(store.layout.check(), METRICS_REDIS_TIMEOUT_S)
    stats = snap["stats"]
    first = next(iter(configs.values()), {})
    return ServiceStatus(
        serving=serving,
        workers=workers,
        workers_agree=all(not config_differences(config, first) for config in configs.values()),
        layout_conflict=store.layout.conflict,
        redis=True,
        redis_full=snap["redis_full"],
        workers_alive=snap["workers_alive"],
        lag_s=round(max(snap["oldest_age_s"].values(), default=0.0), 3),
        backlog=int(sum(lag + pending for lag, pending in snap["streams"].values())),
        shed_steps=int(stats.get("shed_steps", 0)),
        expired_steps=int(stats.get("expired_steps", 0)),
        alarms_retained=snap["alarm_stream_length"],
    )


@router.get(
    "/metrics",
    summary="Prometheus metrics of the API and, via Redis, of the workers",
    response_class=Response,
)
async def metrics(request: Request, client: RedisDep, settings: SettingsDep) -> Response:
    m = request.app.state.metrics
    snap = await _bounded_snapshot(client, settings)  # None: still serve the process's own metrics
    m.redis_view.snapshot = snap or {}
    m.redis_up.set(0 if snap is None else 1)
    return Response(generate_latest(m.registry), media_type=CONTENT_TYPE_LATEST)
