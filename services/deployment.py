"""What every process on one Redis must agree on, and the checks that they do.

A review of day-2 operations (session 20) found that processes of one service could differ without
a word: an API restarted with `HVWATCH_REGION_DEG=0.005` beside a worker at 0.05 stopped all
monitoring (the worker read the new region names as 0.05-degree tiles at latitude 418 N and
committed them empty, `/v1/status` green), and a cusum worker beside an mcusum one reset each other's
statistics at every hand-over (515 restarts in 90 s, 14 of 102 alarmed vehicles never alarmed).

The rules, all decided by the live workers (they hold the state the settings give meaning to):

* One worker configuration (`worker_config`: every setting that changes what a worker computes,
  the layout `HVWATCH_REGION_DEG` and `HVWATCH_PARTITIONS` included, with the predictor graph's
  sha256 and the calibration's digest). Each worker publishes its own beside its heartbeat
  (`keys.WORKER_CONFIGS`). The configuration in force is that of the live worker that joined first;
  a worker of another one refuses to start (exit 2, naming the differences), before it registers,
  or stops when it meets it later (two that joined at once: the later one). A worker that was gone
  longer than its lease (paused, cut off) joins anew: it does not outrank the workers that ran
  meanwhile. So a change of detector, alpha or model is a restart of every worker, the old ones
  stopped first (the due work waits in Redis; a new calibration restarts the statistics, logged).
* One layout for the API: it answers shares 503 with the reason, writing nothing, and is not
  ready while the configuration in force has another layout (checked on the request path every
  `CHECK_EVERY_S`, one check at a time). With no worker alive it accepts: nothing reads its keys
  yet. Every due entry carries its writer's layout (`layout_tag`), and a worker skips (acknowledges,
  counts and logs once) the entries of another layout: an API that wrote before a worker of another
  layout started is never misread. No claim key decides it: a refused process can never take the
  deployment over after a Redis restart or flush, whoever heartbeats first.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import time
from pathlib import Path
from typing import Any

from services import keys, logs
from services.redis_client import time_ms
from services.settings import Settings

CHECK_EVERY_S = 2.0  # the API reads the live workers' configurations this often (on the request path)

# Settings that change what a worker computes from the same shares (the rest are its own: threads,
# batch sizes, block times, connections, tokens)
WORKER_SETTINGS = (
    "region_deg", "partitions",  # the layout: every key name is made of it
    "scenario", "predictor", "detector", "alpha", "noise_level", "lane_width_m", "fusion_gate_m",
    "alarm_episode_gap_s", "target_forget_steps", "max_clock_skew_s", "t_grid_tolerance_s",
    "due_grace_ms", "reorder_wait_ms", "handoff_wait_ms", "worker_max_lag_s", "obs_ttl_s",
    "state_ttl_s", "lease_ttl_ms", "alarms_ttl_s", "alarms_maxlen",
)
LAYOUT_SETTINGS = ("region_deg", "partitions")


class DeploymentConflict(Exception):
    """This process may not run beside the others on this Redis; the message says why and what to do."""


def env_name(setting: str) -> str:
    return f"HVWATCH_{setting.upper()}"


def layout_tag(settings: Settings) -> str:
    """The layout in a due entry: '<region_deg>/<partitions>' (short: it is in every entry)."""
    return f"{settings.region_deg:g}/{settings.partitions}"


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def worker_config(settings: Settings, predictor: Any, detector: Any) -> dict[str, Any]:
    """What a worker computes depends on, beyond the shares: two workers of one deployment agree."""
    graph = getattr(predictor, "path", None)  # an onnxruntime predictor's graph; None for cv
    return {
        **{name: getattr(settings, name) for name in WORKER_SETTINGS},
        "predictor_sha256": file_sha256(graph)[:16] if graph is not None else None,
        "calibration": detector.identity(),
        "threshold": round(float(detector.threshold), 6),
    }


def config_differences(mine: dict[str, Any], theirs: dict[str, Any]) -> list[str]:
    """'NAME mine here, theirs there' for every item that differs (settings by their env name)."""
    names = sorted((set(mine) | set(theirs)) - {"joined_ms"})
    return [f"{env_name(n) if n in WORKER_SETTINGS else n} {mine.get(n)!r} here, {theirs.get(n)!r} there"
            for n in names if mine.get(n) != theirs.get(n)]


def in_force(configs: dict[str, dict[str, Any]], alive: list[str]) -> tuple[str, dict[str, Any]] | None:
    """(name, configuration) of the live worker that joined first (by name at a tie), or None."""
    ranked = sorted((int(configs[n].get("joined_ms", 0)), n) for n in alive if n in configs)
    return (ranked[0][1], configs[ranked[0][1]]) if ranked else None


def config_conflict(name: str, mine: dict[str, Any], configs: dict[str, dict[str, Any]],
                    alive: list[str]) -> str | None:
    """Why worker `name` (configuration `mine`, joined at mine['joined_ms']) must not run beside the
    live workers `alive` (configurations `configs`), or None: its configuration is not the one in
    force, that of the live worker that joined first (itself included)."""
    first = in_force({**configs, name: mine}, sorted({*alive, name}))
    if first is None or first[0] == name or not config_differences(mine, first[1]):
        return None
    diffs = "; ".join(config_differences(mine, first[1]))
    return (f"worker {first[0]} (alive, joined first) runs another configuration ({diffs}): two "
            "configurations reset each other's statistics at every hand-over and lose detections. "
            "Stop the old workers before starting new ones (the due work waits in Redis)")


def layout_conflict(settings: Settings, first: tuple[str, dict[str, Any]] | None) -> str | None:
    """Why an API of `settings` may not write beside the configuration in force (`in_force`), or None."""
    if first is None:
        return None
    name, config = first
    diffs = [f"{env_name(n)} {getattr(settings, n)!r} here, {config.get(n)!r} in worker {name}"
             for n in LAYOUT_SETTINGS if getattr(settings, n) != config.get(n)]
    if not diffs:
        return None
    return (f"the workers run another layout ({'; '.join(diffs)}): key names mean other tiles and "
            "partitions there, and nothing would be monitored; run every API and worker with one "
            f"{' and '.join(env_name(n) for n in LAYOUT_SETTINGS)}")


def read_configs(raw: dict[bytes, bytes]) -> dict[str, dict[str, Any]]:
    """`keys.WORKER_CONFIGS` as read (HGETALL) -> worker name -> configuration (unreadable ones left out)."""
    out: dict[str, dict[str, Any]] = {}
    for name, value in raw.items():
        try:
            config = json.loads(value)
        except ValueError:
            continue
        if isinstance(config, dict):
            out[name.decode() if isinstance(name, bytes) else name] = config
    return out


class ApiLayoutCheck:
    """The API's check against the configuration in force, read every `CHECK_EVERY_S` on the request
    path (as `redis_client.RedisClock` is synced), one read at a time however many requests wait."""

    def __init__(self, client: Any, settings: Settings) -> None:
        self.client, self.settings = client, settings
        self._next_s = 0.0  # monotonic time of the next read (0: at the first request)
        self._reading: asyncio.Task | None = None
        self.conflict: str | None = None  # the last read's reason this API may not write, or None

    async def refresh(self) -> None:
        """Read the live workers' configurations now (Redis errors propagate: the caller's outage
        handling, and the next request reads again). A conflict, and its end, are logged once."""
        if self._reading is None or self._reading.done():
            self._reading = asyncio.ensure_future(self._read())
        await asyncio.shield(self._reading)

    async def _read(self) -> None:
        now_ms = await time_ms(self.client)  # the heartbeats are on Redis's clock (not in a pipeline)
        pipe = self.client.pipeline(transaction=False)
        pipe.zrange(keys.WORKERS, 0, -1, withscores=True)
        pipe.hgetall(keys.WORKER_CONFIGS)
        beats, raw = await pipe.execute()
        alive = sorted(n.decode() for n, at in beats if at >= now_ms - self.settings.lease_ttl_ms)
        before = self.conflict
        self.conflict = layout_conflict(self.settings, in_force(read_configs(raw), alive))
        if self.conflict != before:
            logs.log("api", f"refusing shares: {self.conflict}" if self.conflict else
                     "accepting shares again: the workers run this API's layout")
        self._next_s = time.monotonic() + CHECK_EVERY_S

    async def check(self) -> None:
        """DeploymentConflict unless this API's layout is that of the workers (or none is alive)."""
        if time.monotonic() >= self._next_s:
            await self.refresh()
        if self.conflict:
            raise DeploymentConflict(self.conflict)
