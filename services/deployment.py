"""What every process on one Redis must agree on, and the checks that they do.

Two agreements, each checked against Redis where the processes meet:

* The layout (`HVWATCH_REGION_DEG`, `HVWATCH_PARTITIONS`): every key of a region's data is named
  from it (`services.keys`). An API and a worker of different layouts stopped all monitoring without
  a word: the worker read region names of 0.005-degree tiles as 0.05-degree ones (latitude 418 N)
  and committed empty steps, while `/v1/status` stayed green (review, session 20). The first process
  claims its layout (`keys.LAYOUT`); every live process refreshes the claim (the API every
  `LAYOUT_REFRESH_S`, a worker at each heartbeat), and it lapses `LAYOUT_FRESH_MS` after the last of
  them stops. A process of another layout is refused while it holds: a worker at start (exit 2) or,
  met later, it stops; the API answers shares 503 with the reason and is not ready. A new layout
  started once the old one's processes are all gone is logged as claimed; the old layout's data is
  left to expire (its statistics are not carried over: they restart at zero).
* The worker configuration (`worker_config`: scenario, predictor graph, detector and calibration,
  alpha, lane width, noise level): two workers of different ones reset each other's statistics at
  every hand-over (515 restarts in 90 s and 14 of 102 alarmed vehicles never alarmed, in the same
  review). Each worker publishes its own beside its heartbeat (`keys.WORKER_CONFIGS`); a worker whose
  configuration differs from that of a live worker that joined before it refuses to start, or stops
  if both joined at once. Stop the old workers before starting the new ones (a gap of a few seconds:
  the due work waits in Redis, nothing is lost).
"""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path
from typing import Any

from services import keys, logs
from services.settings import Settings

LAYOUT_FRESH_MS = 10_000  # a layout claim lapses this long after its last process stopped refreshing it
LAYOUT_REFRESH_S = 2.0  # the API refreshes its claim this often (a worker at each heartbeat, ~1 s)

# KEYS[1] the layout; ARGV[1] this process's layout (canonical JSON), ARGV[2] the claim's lifetime (ms).
# -> {'claimed' | 'held' | 'other', the layout held}: one round trip, and two processes claiming at
# once cannot both win
CLAIM_LAYOUT_LUA = """
local current = redis.call('GET', KEYS[1])
if current and current ~= ARGV[1] then
  return {'other', current}
end
redis.call('SET', KEYS[1], ARGV[1], 'PX', ARGV[2])
if current then
  return {'held', current}
end
return {'claimed', ARGV[1]}
"""

LAYOUT_SETTINGS = {"region_deg": "HVWATCH_REGION_DEG", "partitions": "HVWATCH_PARTITIONS"}


class DeploymentConflict(Exception):
    """This process may not run beside the others on this Redis; the message says why and what to do."""


def layout_json(settings: Settings) -> str:
    """The layout as canonical JSON: every process of one layout writes the same bytes."""
    return json.dumps({name: getattr(settings, name) for name in LAYOUT_SETTINGS}, sort_keys=True)


def layout_conflict(mine: str, held: str | bytes) -> str:
    """The reason a process of layout `mine` may not run while Redis holds layout `held`."""
    ours, theirs = json.loads(mine), json.loads(held)
    diffs = "; ".join(f"{env} {ours[name]:g} here, {theirs.get(name)} in Redis"
                      for name, env in LAYOUT_SETTINGS.items() if ours[name] != theirs.get(name))
    return (f"the processes on this Redis run another layout ({diffs}): key names mean other tiles and "
            "partitions there, and nothing would be monitored. Run every API and worker with one "
            f"{' and '.join(LAYOUT_SETTINGS.values())}; a new layout can start "
            f"{LAYOUT_FRESH_MS / 1000:g} s after the last process of the old one stopped")


def claim_reply(reply: list[Any], mine: str) -> str:
    """'claimed' or 'held' (this layout's claim was made or refreshed), or DeploymentConflict."""
    status, held = (v.decode() if isinstance(v, bytes) else v for v in reply)
    if status == "other":
        raise DeploymentConflict(layout_conflict(mine, held))
    return status


class LayoutClaim:
    """This process's claim on the layout (sync client: the worker)."""

    def __init__(self, client: Any, settings: Settings) -> None:
        self.layout = layout_json(settings)
        self._script = client.register_script(CLAIM_LAYOUT_LUA)

    def refresh(self) -> str:
        return claim_reply(self._script(keys=[keys.LAYOUT], args=[self.layout, LAYOUT_FRESH_MS]), self.layout)


class AsyncLayoutClaim:
    """The API's claim (async client), refreshed on the request path when `LAYOUT_REFRESH_S` has
    passed, as `redis_client.RedisClock` is synced: an idle API lets it lapse, and its next share
    finds out whether another layout took Redis meanwhile, before writing anything."""

    def __init__(self, client: Any, settings: Settings) -> None:
        self.layout = layout_json(settings)
        self._script = client.register_script(CLAIM_LAYOUT_LUA)
        self._next_s = 0.0  # monotonic time of the next refresh (0: at the first request)
        self.conflict: str | None = None  # the last refresh's reason this API may not write, or None

    async def refresh(self) -> None:
        """Claim or refresh now (Redis errors propagate: the caller's outage handling; the claim is
        then tried again at the next request). A conflict, and its end, are logged once."""
        reply = await self._script(keys=[keys.LAYOUT], args=[self.layout, LAYOUT_FRESH_MS])
        before = self.conflict
        try:
            status = claim_reply(reply, self.layout)
        except DeploymentConflict as exc:
            self.conflict = str(exc)
        else:
            self.conflict = None
            if status == "claimed":
                logs.log("api", f"layout {self.layout} claimed on this Redis")
        if self.conflict != before:
            logs.log("api", f"refusing shares: {self.conflict}" if self.conflict else "layout agreed again")
        self._next_s = time.monotonic() + LAYOUT_REFRESH_S

    async def check(self) -> None:
        """DeploymentConflict unless this API's layout is the one the processes on Redis run."""
        if time.monotonic() >= self._next_s:
            await self.refresh()
        if self.conflict:
            raise DeploymentConflict(self.conflict)


# ------------------------------------------------------------------------------ worker configuration


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def worker_config(settings: Settings, predictor: Any, detector: Any) -> dict[str, Any]:
    """What a worker's alarms depend on, beyond the layout: two workers of one deployment must agree."""
    graph = getattr(predictor, "path", None)  # an onnxruntime predictor's graph; None for cv
    return {
        "scenario": settings.scenario,
        "predictor": settings.predictor,
        "predictor_sha256": file_sha256(graph)[:16] if graph is not None else None,
        "detector": detector.kind,
        "calibration": detector.identity(),
        "alpha": settings.alpha,
        "threshold": round(float(detector.threshold), 6),
        "noise_level": settings.noise_level,
        "lane_width_m": settings.lane_width_m,
    }


def config_differences(mine: dict[str, Any], theirs: dict[str, Any]) -> list[str]:
    """'name: mine here, theirs there' for every item that differs."""
    names = sorted((set(mine) | set(theirs)) - {"joined_ms"})
    return [f"{name} {mine.get(name)!r} here, {theirs.get(name)!r} there"
            for name in names if mine.get(name) != theirs.get(name)]


def config_conflict(name: str, mine: dict[str, Any], configs: dict[str, dict[str, Any]],
                    alive: list[str]) -> str | None:
    """Why worker `name` (configuration `mine`, joined at mine['joined_ms']) must not run beside the
    live workers `alive` (configurations `configs`), or None. The worker that joined later yields
    (by name when both joined in the same ms), so one configuration stays whatever the timing."""
    key = (mine["joined_ms"], name)
    for other in sorted(alive):
        theirs = configs.get(other)
        if other == name or theirs is None or not config_differences(mine, theirs):
            continue
        if (int(theirs.get("joined_ms", 0)), other) < key:
            diffs = "; ".join(config_differences(mine, theirs))
            return (f"worker {other} (alive) runs another configuration ({diffs}): two configurations "
                    "reset each other's statistics at every hand-over and lose detections. Stop the old "
                    "workers before starting new ones (the due work waits in Redis)")
    return None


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
