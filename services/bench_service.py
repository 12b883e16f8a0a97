"""`hvwatch bench-service`: the service's own figures on this machine, printed and written as JSON.

Everything real and on loopback: a private redis-server, `hvwatch api` (uvicorn) and `hvwatch worker`
as child processes, an HTTP load client and a WebSocket subscriber in this process.

1. Ingest: POST /v1/shares:batch with one 10 Hz step of a synthetic fleet per request (a gateway),
   as fast as `--connections` concurrent clients go -> requests/s and observations/s; and single
   POST /v1/shares -> requests/s.
2. Inference: the worker's predictor (`models.runtime`, h = 1) on real model inputs at batch sizes
   64, 512 and 2048 -> ms per batch (median of repeats) and target-steps/s.
3. Observation to alarm: the fleet (`--targets` HVs, CAVs every third vehicle, some HVs swerving and
   braking at staggered times) posted at 10 Hz real time, one batch per step; latency of an alarm =
   its arrival on the socket - the send time of the request that carried its step -> p50/p99.
   Also the worker's own view (first observation -> detector commit) from /metrics.

The synthetic fleet: one long 3-lane highway heading east at ~25 m/s, platoons of 60 vehicles 100 m
apart (so it spans several region tiles), the CAVs in the middle lane each reporting the HVs of its
platoon within 30 m (about six, each HV seen by about three CAVs, as
occlusion leaves a real CAV its near neighbours); abnormal HVs brake at 7 m/s^2 and swerve one lane
over 1 s.
"""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import orjson

from api.schemas import STEP_HZ, STEP_S
from services.files import write_json
from services.geo import local_m_to_lonlat

ORIGIN_LON, ORIGIN_LAT = -72.2540, 41.8077
LANE_WIDTH_M = 3.2
SEGMENT_GAP_M = 100.0
GAP_M = 18.0
SENSOR_RANGE_M = 60.0
CAV_TOKEN = "bench-cav"
SUB_TOKEN = "bench-sub"


@dataclass
class SyntheticFleet:
    ids: list[str]
    is_cav: np.ndarray
    lon: np.ndarray  # [S, V]
    lat: np.ndarray
    sensed: list[np.ndarray]  # per CAV (index into vehicles): the HVs it reports, per step [S][C] -> idx
    abnormal: list[str]


def synthetic_fleet(n_hv: int, steps: int, abnormal_share: float = 0.05, seed: int = 0) -> SyntheticFleet:
    """`n_hv` HVs plus CAVs (every third vehicle) on parallel roads; see the module docstring."""
    rng = np.random.default_rng(seed)
    n = int(np.ceil(n_hv * 1.5))
    is_cav = (np.arange(n) % 3) == 1
    n = min(n, int(np.flatnonzero(~is_cav)[n_hv - 1]) + 1) if n_hv > 0 else 0
    is_cav = is_cav[:n]
    per_road = 60  # vehicles per road segment: 3 lanes x 20, segments end to end along one highway
    road = np.arange(n) // per_road
    k = np.arange(n) % per_road
    lane = k % 3
    x0 = road * (20 * GAP_M + SEGMENT_GAP_M) + (k // 3) * GAP_M + rng.uniform(-1.0, 1.0, n)
    y0 = lane * LANE_WIDTH_M
    v = 25.0 + rng.uniform(-1.0, 1.0, n)
    t = np.arange(steps) * STEP_S
    x = x0[None, :] + v[None, :] * t[:, None]
    y = np.repeat(y0[None, :], steps, axis=0)
    hv = np.flatnonzero(~is_cav)
    n_ab = int(round(abnormal_share * len(hv)))
    ab = rng.choice(hv, size=n_ab, replace=False) if n_ab else np.zeros(0, dtype=np.int64)
    starts = rng.integers(40, max(41, steps - 20), size=len(ab))
    for i, s0 in zip(ab, starts, strict=True):
        ks = np.maximum(np.arange(steps) - s0, 0) * STEP_S
        after = np.arange(steps) >= s0
        x[:, i] += np.where(after, -0.5 * 7.0 * np.minimum(ks, 1.5) ** 2 - 10.5 * np.maximum(ks - 1.5, 0), 0)
        y[:, i] += np.where(after, LANE_WIDTH_M * np.sin(np.minimum(ks, 1.0) * np.pi / 2), 0)
    lon, lat = local_m_to_lonlat(x, y, ORIGIN_LON, ORIGIN_LAT)
    ids = [f"cav-{i}" if is_cav[i] else f"hv-{i}" for i in range(n)]
    cavs = np.flatnonzero(is_cav)
    # a CAV reports the HVs of its own road within +-30 m along it (occlusion keeps real CAVs to their
    # near neighbours: a handful of HVs each); sorted by road then east for a banded search
    sensed = []
    hv_road = road[hv]
    for s in range(steps):
        order = np.lexsort((x[s, hv], hv_road))
        key = hv_road[order] * 1e7 + x[s, hv][order]
        ckey = road[cavs] * 1e7 + x[s, cavs]
        lo = np.searchsorted(key, ckey - SENSOR_RANGE_M / 2)
        hi = np.searchsorted(key, ckey + SENSOR_RANGE_M / 2)
        sensed.append([hv[order[a:b]] for a, b in zip(lo.tolist(), hi.tolist(), strict=True)])
    return SyntheticFleet(ids, is_cav, lon, lat, sensed, [ids[i] for i in ab])


def step_body(fleet: SyntheticFleet, s: int, t_s: float, seq: int) -> bytes:
    """One `api.schemas.ShareBatch` with every CAV's message at step s."""
    lon, lat = fleet.lon[s], fleet.lat[s]
    msgs = []
    for c, seen in zip(np.flatnonzero(fleet.is_cav), fleet.sensed[s], strict=True):
        msgs.append(
            {
                "cav_id": fleet.ids[c],
                "seq": seq,
                "t": t_s,
                "own": {"lat": float(lat[c]), "lon": float(lon[c])},
                "sensed": [
                    {"object_id": fleet.ids[i], "lat": float(lat[i]), "lon": float(lon[i])}
                    for i in seen.tolist()
                ],
            }
        )
    return orjson.dumps({"messages": msgs})


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Stack:
    """redis-server + `hvwatch api` + `hvwatch worker` as children, stopped on exit."""

    def __init__(self, env_extra: dict[str, str]) -> None:
        self.workdir = Path(tempfile.mkdtemp(prefix="hvwatch-bench-"))
        self.redis_url = ""  # set when the stack starts
        self.api_port = _free_port()
        self.procs: list[subprocess.Popen[bytes]] = []
        self.env = dict(os.environ)
        self.env.update(
            {
                "HVWATCH_CAV_TOKENS": CAV_TOKEN,
                "HVWATCH_SUBSCRIBER_TOKENS": SUB_TOKEN,
            }
        )
        self.env.update(env_extra)
        self.url = f"http://127.0.0.1:{self.api_port}"

    def __enter__(self) -> Stack:
        self.worker_log = (self.workdir / "worker.log").open("w")
        from services.run import start_redis  # the same private redis-server as `hvwatch up`

        redis_proc, self.redis_url = start_redis(self.workdir)
        self.procs.append(redis_proc)
        self.env["HVWATCH_REDIS_URL"] = self.redis_url
        cli = [sys.executable, "-m", "services.cli"]
        self.procs.append(subprocess.Popen([*cli, "api", "--port", str(self.api_port)], env=self.env))
        self.procs.append(
            subprocess.Popen([*cli, "worker", "--name", "bench-worker"], env=self.env, stderr=self.worker_log)
        )
        import httpx

        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            try:
                if httpx.get(f"{self.url}/readyz", timeout=1).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        self.__exit__(None, None, None)
        raise RuntimeError("the API did not become ready")

    def wait_drained(self, timeout_s: float = 120.0) -> float:
        """Seconds until the worker has no due entry left (lag and pending 0 on every stream)."""
        import redis

        from services import keys

        client = redis.Redis.from_url(self.redis_url)
        started = time.monotonic()
        while time.monotonic() - started < timeout_s:
            busy = 0
            for name in client.scan_iter(match=keys.due_stream(0).replace("{p0}", "{p*}")):
                for g in client.xinfo_groups(name):
                    busy += int(g["pending"]) + int(g.get("lag") or 0)
            if busy == 0:
                return time.monotonic() - started
            time.sleep(0.2)
        raise RuntimeError("the worker did not drain its streams")

    def worker_log_tail(self) -> str:
        self.worker_log.flush()
        return (self.workdir / "worker.log").read_text()[-2000:]

    def __exit__(self, *exc: object) -> None:
        for proc in reversed(self.procs):
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in reversed(self.procs):
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
        shutil.rmtree(self.workdir, ignore_errors=True)


async def bench_ingest(
    url: str, bodies: list[bytes], single: list[bytes], connections: int, n_obs: int
) -> dict[str, Any]:
    import aiohttp  # a tenth of httpx's CPU per request: the client shares the cores it measures

    headers = {"Authorization": f"Bearer {CAV_TOKEN}", "content-type": "application/json"}
    out: dict[str, Any] = {}
    for name, path, payloads, obs_per in (
        ("batch", "/v1/shares:batch", bodies, n_obs),
        ("single", "/v1/shares", single, 0),
    ):
        queue = list(payloads)
        codes: dict[int, int] = {}

        async def run(
            client: aiohttp.ClientSession,
            queue: list[bytes] = queue,
            path: str = path,
            codes: dict[int, int] = codes,
        ) -> None:
            while queue:
                body = queue.pop()
                async with client.post(url + path, data=body, headers=headers) as r:
                    await r.read()
                    codes[r.status] = codes.get(r.status, 0) + 1

        async with aiohttp.ClientSession(connector=aiohttp.TCPConnector(limit=connections),
                                         timeout=aiohttp.ClientTimeout(total=60)) as client:
            started = time.perf_counter()
            await asyncio.gather(*(run(client) for _ in range(connections)))
            elapsed = time.perf_counter() - started
        n = len(payloads)
        out[name] = {"requests": n, "seconds": elapsed, "requests_per_s": n / elapsed, "status_codes": codes}
        if obs_per:
            out[name]["observations_per_s"] = n * obs_per / elapsed
            out[name]["messages_per_request"] = None
    return out


def bench_inference(settings: Any, repeats: int = 7) -> dict[str, Any]:
    from services.windows import HIST_POINTS, N_MAX
    from services.worker import load_models

    predictor, _detector = load_models(settings)
    rng = np.random.default_rng(0)
    out = {}
    for batch in (64, 512, 2048):
        hist = np.cumsum(rng.normal(0, 0.3, (batch, HIST_POINTS, 2)), axis=1).astype(np.float32)
        hist -= hist[:, -1:, :]
        nbr = (hist[:, None] + rng.normal(0, 5, (batch, N_MAX, 1, 2))).astype(np.float32)
        mask = (rng.random((batch, N_MAX)) < 0.6).astype(np.float32)
        predictor.predict(hist, nbr, mask)
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            predictor.predict(hist, nbr, mask)
            times.append(time.perf_counter() - t0)
        ms = float(np.median(times) * 1000)
        out[str(batch)] = {"ms_per_batch": ms, "target_steps_per_s": batch / (ms / 1000)}
    return out


async def bench_latency(url: str, fleet: SyntheticFleet, seconds: float) -> dict[str, Any]:
    import aiohttp
    import websockets

    steps = fleet.lon.shape[0]
    n_steps = min(steps, int(seconds * STEP_HZ))
    t0 = round(time.time() + 1.0, 1)
    bodies = [step_body(fleet, s, round(t0 + s * STEP_S, 1), s) for s in range(n_steps)]
    sent_at: dict[int, float] = {}
    arrivals: list[tuple[int, float, str]] = []
    ws_url = "ws://" + url[len("http://") :] + "/v1/alarms"
    done = asyncio.Event()
    late: list[float] = []
    codes: dict[int, int] = {}

    async def subscriber(ready: asyncio.Event) -> None:
        async with websockets.connect(ws_url, max_queue=None,
                                      additional_headers={"Authorization": f"Bearer {SUB_TOKEN}"}) as ws:
            await ws.recv()  # hello
            ready.set()
            while not done.is_set():
                try:
                    text = await asyncio.wait_for(ws.recv(), 0.5)
                except TimeoutError:
                    continue
                alarm = json.loads(text)
                if alarm.get("type") == "alarm":
                    arrivals.append((int(alarm["step"]), time.time(), alarm["target_id"]))

    async def post(client: aiohttp.ClientSession, s: int) -> None:
        sent_at[round(t0 * STEP_HZ) + s] = time.time()
        async with client.post(
            url + "/v1/shares:batch",
            data=bodies[s],
            headers={"Authorization": f"Bearer {CAV_TOKEN}", "content-type": "application/json"},
        ) as r:
            await r.read()
            codes[r.status] = codes.get(r.status, 0) + 1

    ready = asyncio.Event()
    sub = asyncio.create_task(subscriber(ready))
    await asyncio.wait_for(ready.wait(), 10)
    async with aiohttp.ClientSession(connector=aiohttp.TCPConnector(limit=8),
                                     timeout=aiohttp.ClientTimeout(total=30)) as client:
        tasks = []
        start = time.monotonic()
        for s in range(n_steps):
            due = start + s * STEP_S
            delay = due - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)
            else:
                late.append(-delay)
            tasks.append(asyncio.create_task(post(client, s)))  # open loop: never wait for the reply
        await asyncio.gather(*tasks)
    await asyncio.sleep(2.0)
    done.set()
    await sub
    lat = np.array([arr - sent_at[step] for step, arr, _ in arrivals if step in sent_at]) * 1000
    res: dict[str, Any] = {
        "steps": n_steps,
        "alarms": len(lat),
        "status_codes": codes,
        "send_lateness_ms_p99": float(np.percentile(late, 99) * 1000) if late else 0.0,
    }
    if len(lat):
        res.update(
            {
                "obs_to_alarm_ms_p50": float(np.percentile(lat, 50)),
                "obs_to_alarm_ms_p99": float(np.percentile(lat, 99)),
                "obs_to_alarm_ms_max": float(lat.max()),
            }
        )
    return res


def _hist_quantile(text: str, name: str, q: float) -> float | None:
    import re

    buckets = []
    for m in re.finditer(rf'^{name}_bucket{{le="([^"]+)"}} (\S+)$', text, re.M):
        buckets.append((float("inf") if m.group(1) == "+Inf" else float(m.group(1)), float(m.group(2))))
    if not buckets or buckets[-1][1] == 0:
        return None
    total = buckets[-1][1]
    for le, count in buckets:
        if count >= q * total:
            return le
    return None


def run(args: Any) -> int:
    from services.settings import load_settings

    predictor = args.predictor
    env = {"HVWATCH_PREDICTOR": predictor, "HVWATCH_MAX_CLOCK_SKEW_S": "0", "HVWATCH_DUE_GRACE_MS": "30"}
    settings = load_settings(predictor=predictor)  # SettingsError names a bad HVWATCH_* variable
    report: dict[str, Any] = {"targets": args.targets, "predictor": predictor, "machine_cpus": os.cpu_count()}
    print(f"bench-service: building a synthetic fleet of {args.targets} HVs ...", flush=True)
    fleet = synthetic_fleet(args.targets, steps=max(60, int(args.seconds * STEP_HZ) + 10))
    n_obs = sum(len(x) for x in fleet.sensed[0]) + int(fleet.is_cav.sum())
    print(f"  {int(fleet.is_cav.sum())} CAVs, {n_obs} positions per step, {len(fleet.abnormal)} abnormal HVs")
    report["inference"] = bench_inference(settings)
    with Stack(env) as stack:
        # the ingest figure's steps lie an hour back (the skew check is off), so they never share a
        # region step with the latency run's
        t_now = round(time.time() - 3600.0, 1)  # on the 10 Hz grid (HVWATCH_T_GRID_TOLERANCE_S)
        bodies = [
            step_body(fleet, s % fleet.lon.shape[0], round(t_now + STEP_S * s, 1), 10_000 + s)
            for s in range(args.ingest_requests)
        ]
        single = [
            orjson.dumps(
                {
                    "cav_id": f"cav-s{i % 50}",
                    "seq": i,
                    "t": t_now,
                    "own": {"lat": ORIGIN_LAT, "lon": ORIGIN_LON},
                    "sensed": [{"object_id": f"o{i % 7}", "lat": ORIGIN_LAT + 1e-4, "lon": ORIGIN_LON}],
                }
            )
            for i in range(args.ingest_requests * 10)
        ]
        report["ingest"] = asyncio.run(bench_ingest(stack.url, bodies, single, args.connections, n_obs))
        report["ingest"]["batch"]["messages_per_request"] = int(fleet.is_cav.sum())
        report["ingest"]["worker_backlog_drain_s"] = stack.wait_drained()
        report["latency"] = asyncio.run(bench_latency(stack.url, fleet, args.seconds))
        import httpx

        metrics = httpx.get(f"{stack.url}/metrics", timeout=10).text
        report["latency"]["worker_obs_to_commit_s_p50_bucket"] = _hist_quantile(
            metrics, "hvwatch_worker_obs_to_commit_seconds", 0.5
        )
        report["latency"]["worker_obs_to_commit_s_p99_bucket"] = _hist_quantile(
            metrics, "hvwatch_worker_obs_to_commit_seconds", 0.99
        )
        if not report["latency"].get("alarms"):
            print(stack.worker_log_tail(), file=sys.stderr)
    _print(report)
    if args.json:
        write_json(args.json, report)
        print(f"written {args.json}")
    return 0


def _print(report: dict[str, Any]) -> None:
    ing = report["ingest"]
    print(
        f"ingest  batch : {ing['batch']['requests_per_s']:8.1f} requests/s, "
        f"{ing['batch']['observations_per_s']:10.0f} observations/s "
        f"({ing['batch']['messages_per_request']} messages per request) {ing['batch']['status_codes']}"
    )
    print(
        f"ingest  single: {ing['single']['requests_per_s']:8.1f} requests/s {ing['single']['status_codes']}"
    )
    for batch, r in report["inference"].items():
        print(
            f"inference {report['predictor']} batch {batch:>5}: {r['ms_per_batch']:7.2f} ms "
            f"({r['target_steps_per_s']:9.0f} target-steps/s)"
        )
    lat = report["latency"]
    if "obs_to_alarm_ms_p50" in lat:
        print(
            f"obs->alarm at 10 Hz with {report['targets']} targets: p50 {lat['obs_to_alarm_ms_p50']:.1f} ms, "
            f"p99 {lat['obs_to_alarm_ms_p99']:.1f} ms over {lat['alarms']} alarms "
            f"(worker obs->commit p99 <= {lat['worker_obs_to_commit_s_p99_bucket']} s)"
        )
    else:
        print(f"obs->alarm: no alarm arrived ({lat})")
