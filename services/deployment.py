"""What every process on one Redis must agree on, and the checks that they do.

A review of day-2 operations (session 20) found that processes of one service could differ without
a word: an API restarted with `HVWATCH_REGION_DEG=0.005` beside a worker at 0.05 stopped all
monitoring (the worker read the new region names as 0.05-degree tiles at latitude 418 N and
committed them empty, `/v1/status` green), and a cusum worker beside an mcusum one reset each other's
statistics at every hand-over (515 restarts in 90 s, 14 of 102 alarmed vehicles never alarmed).

The rules, all decided by the live workers (they hold the state the settings give meaning to):

* One worker configuration (`worker_config`: every setting that changes what a worker computes, the
  layout `HVWATCH_REGION_DEG` and `HVWATCH_PARTITIONS` included, with the predictor graph's sha256
  and the calibration's digest). Each worker publishes its own beside its heartbeat
  (`keys.WORKER_CONFIGS`). The configuration in force is that of the live worker that joined first;
  a worker of another one refuses to start (exit 2, naming the differences), before it registers, or
  stops when it meets it later (two that joined at once: the later one); so does one beside a live
  worker that publishes no configuration (an older version). Each configuration carries its
  heartbeat and lease, so aliveness never depends on the reader's settings. A worker whose
  heartbeats stopped longer than its lease while Redis answered it (it was paused) joins anew: it
  does not outrank the workers that ran meanwhile. Cut off by an outage (a Redis restart or hang,
  a network partition) it keeps its place, so a configuration once refused never comes into force
  while a worker of the one in force lives (a crash-looping refused worker may reconnect first
  after a Redis hang: it runs until the workers in force are back, then stops); the price: a worker
  cut off alone and never stopped comes back in force, and workers of a new configuration started
  meanwhile stop. So a change of detector, alpha or model is a restart of every worker, the old ones
  stopped first (the due work waits in Redis; a new calibration restarts the statistics, logged).
* One layout for the API: it answers shares 503 with the reason, writing nothing, and is not ready
  while the configuration in force has another layout (checked on the request path every
  `CHECK_EVERY_S`, one check at a time). With no worker alive it goes on as it was: an API never
  refused accepts (nothing reads its keys yet), a refused one stays refused until a worker of its
  layout is alive (a Redis restart or flush empties the heartbeats for a few seconds). Every due
  entry carries its writer's layout (`layout_tag`), and a worker skips (acknowledges, counts and
  logs once) the entries of another layout: an API that wrote before a worker of another layout
  started is never misread. No claim key decides it.
"""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import Sequence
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
PROCESS_FIELDS = {"joined_ms", "heartbeat_ms"}  # of a published configuration, the process's own


class DeploymentConflict(Exception):
    """This process may not run beside the others on this Redis; the message says why and what to do."""


def env_name(setting: str) -> str:
    return f"HVWATCH_{setting.upper()}"


def layout_tag(settings: Settings) -> str:
    """The layout in a due entry: '<region_deg>/<partitions>' (short: it is in every entry)."""
    return f"{settings.region_deg:g}/{settings.partitions}"


def worker_config(settings: Settings, predictor: Any, detector: Any) -> dict[str, Any]:
    """What a worker computes depends on, beyond the shares: two workers of one deployment agree."""
    sha256 = getattr(predictor, "sha256", None)  # its graph's, checked against its card; None for cv
    return {
        **{name: getattr(settings, name) for name in WORKER_SETTINGS},
        "predictor_sha256": sha256[:16] if sha256 else None,
        "calibration": detector.identity(),
        "threshold": round(float(detector.threshold), 6),
    }


def config_differences(mine: dict[str, Any], theirs: dict[str, Any]) -> list[str]:
    """'NAME mine here, theirs there' for every item that differs (settings by their env name)."""
    names = sorted((set(mine) | set(theirs)) - PROCESS_FIELDS)
    return [f"{env_name(n) if n in WORKER_SETTINGS else n} {mine.get(n)!r} here, {theirs.get(n)!r} there"
            for n in names if mine.get(n) != theirs.get(n)]


def alive_configs(configs: dict[str, dict[str, Any]], now_ms: int) -> dict[str, dict[str, Any]]:
    """The configurations of live workers: heartbeat within their own lease (each publishes both, so
    a reader's own HVWATCH_LEASE_TTL_MS does not decide: an API at 200 ms saw no worker alive)."""
    return {name: c for name, c in configs.items()
            if int(c.get("heartbeat_ms", 0)) >= now_ms - int(c.get("lease_ttl_ms", 0))}


def in_force(alive: dict[str, dict[str, Any]]) -> tuple[str, dict[str, Any]] | None:
    """(name, configuration) of the live worker that joined first (by name at a tie), or None."""
    ranked = sorted((int(c.get("joined_ms", 0)), n) for n, c in alive.items())
    return (ranked[0][1], alive[ranked[0][1]]) if ranked else None


def config_conflict(name: str, mine: dict[str, Any], alive: dict[str, dict[str, Any]],
                    unconfigured: Sequence[str] = ()) -> str | None:
    """Why worker `name` (configuration `mine`, joined at mine['joined_ms']) must not run beside the
    live workers (`alive`: their configurations; `unconfigured`: live ones that publish none, of an
    older version), or None: its configuration is not the one in force, that of the live worker that
    joined first (itself included)."""
    if unconfigured:
        return (f"worker {sorted(unconfigured)[0]} (alive) publishes no configuration (an older version): "
                "its settings cannot be checked against this one's. Stop the old workers before starting "
                "new ones (the due work waits in Redis)")
    first = in_force({**alive, name: mine})
    if first is None or first[0] == name or not config_differences(mine, first[1]):
        return None
    other, theirs = first
    diffs = "; ".join(config_differences(mine, theirs))
    age_s = (int(mine.get("heartbeat_ms", 0)) - int(theirs.get("heartbeat_ms", 0))) / 1000
    return (f"worker {other} (alive, joined first) runs another configuration ({diffs}): two "
            "configurations reset each other's statistics at every hand-over and lose detections. "
            "Stop the old workers before starting new ones (the due work waits in Redis); its last "
            f"heartbeat was {max(age_s, 0.0):.1f} s ago, and it counts as alive for its lease "
            f"({int(theirs.get('lease_ttl_ms', 0)) / 1000:g} s) after that")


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
        first = in_force(alive_configs(read_configs(await self.client.hgetall(keys.WORKER_CONFIGS)), now_ms))
        before = self.conflict
        if first is not None:
            self.conflict = layout_conflict(self.settings, first)
        # else no worker is alive (none yet, or a Redis restarted or flushed: they come back within
        # their retry): as before, so that a refused API does not write, between its workers'
        # heartbeats, what they would skip as another layout's
        if self.conflict != before:
            logs.log("api", f"refusing shares: {self.conflict}" if self.conflict else
                     f"accepting shares again: worker {first[0] if first else '?'} runs this API's layout")
        self._next_s = time.monotonic() + CHECK_EVERY_S

    async def check(self) -> None:
        """DeploymentConflict unless this API's layout is that of the workers (or none is alive)."""
        if time.monotonic() >= self._next_s:
            await self.refresh()
        if self.conflict:
            raise DeploymentConflict(self.conflict)
