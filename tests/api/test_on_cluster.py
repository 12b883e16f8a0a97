"""The API with its worker on a Redis Cluster (`tests/services/test_cluster.py` for the worker alone)."""

from __future__ import annotations

import asyncio
import json
import threading
import time

import pytest
import websockets
from service_fleet import build_fleet, messages_at
from service_live import SUB_TOKEN, LiveApi, service_settings, start_api

from services import keys, redis_client
from services.worker import Worker


@pytest.mark.parametrize(
    ("fixture", "routed"),
    [("redis_cluster_url", False), ("redis_cluster3_url", True)],
    ids=["one-node", "three-nodes"],
)
def test_the_service_runs_on_a_cluster(request: pytest.FixtureRequest, fixture: str, routed: bool) -> None:
    """Shares over HTTP, the worker, an alarm over the WebSocket, a replay with `since`, the target
    view and the metrics, all on a Redis Cluster (one node: the slot rule; three nodes through
    RedisCluster clients: the routing too)."""
    settings = service_settings(request.getfixturevalue(fixture), redis_cluster=routed)
    server, thread, url = start_api(settings)
    api = LiveApi(url, settings)
    worker = Worker(settings, "w-cluster-live")
    worker_thread = threading.Thread(target=worker.run, daemon=True)
    worker_thread.start()
    live: list[dict] = []
    subscribed = threading.Event()

    async def listen() -> None:  # live alarms, through the API's hub (XREAD of the alarm stream)
        async with websockets.connect(f"{api.ws_url}/v1/alarms?token={SUB_TOKEN}&targets=hv-0") as ws:
            assert json.loads(await ws.recv())["type"] == "hello"
            subscribed.set()
            live.append(json.loads(await asyncio.wait_for(ws.recv(), 60)))

    listener = threading.Thread(target=lambda: asyncio.run(listen()), daemon=True)
    try:
        with api.client(SUB_TOKEN) as c:
            assert c.get("/readyz").json()["redis"] is True
        listener.start()
        assert subscribed.wait(10)
        fleet = build_fleet(steps=110, abnormal_at=60)
        t0 = round(time.time() - 12.0, 1)  # 11 s of steps posted within a second: none ahead of the clock
        with api.client() as c:
            for s in range(fleet.x_m.shape[0]):
                r = c.post("/v1/shares:batch", json={"messages": messages_at(fleet, s, t0)})
                assert r.status_code == 202, r.text
                time.sleep(0.005)
        client = redis_client.sync_client(settings)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not any(
            f[b"target_id"] == b"hv-0" for _i, f in client.xrange(keys.ALARMS)
        ):
            time.sleep(0.1)
        stored = client.xrange(keys.ALARMS)
        assert any(f[b"target_id"] == b"hv-0" for _i, f in stored), "no alarm for the swerving target"
        listener.join(30)
        assert live and live[0]["target_id"] == "hv-0"
        assert live[0]["id"] in {i.decode() for i, f in stored if f[b"target_id"] == b"hv-0"}

        async def replay() -> list[dict]:
            query = f"token={SUB_TOKEN}&since=0-0"
            async with websockets.connect(f"{api.ws_url}/v1/alarms?{query}") as ws:
                hello = json.loads(await ws.recv())
                assert hello["type"] == "hello" and hello["gap"] is False
                return [json.loads(await asyncio.wait_for(ws.recv(), 10)) for _ in stored]

        frames = asyncio.run(replay())
        assert [f["id"] for f in frames] == [i.decode() for i, _f in stored]
        with api.client(SUB_TOKEN) as c:
            view = c.get("/v1/targets/hv-0")
            assert view.status_code == 200, view.text
            assert view.json()["last_alarm_step"] is not None
            metrics = c.get("/metrics")
            assert metrics.status_code == 200
            assert f"hvwatch_alarm_stream_length {len(stored)}.0" in metrics.text
    finally:
        worker.stop_event.set()
        worker_thread.join(timeout=10)
        server.should_exit = True
        thread.join(timeout=10)
