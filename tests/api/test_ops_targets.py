"""GET /healthz, /readyz, /metrics and /v1/targets/{id} on a real server."""

from __future__ import annotations

import time

from service_live import CAV_TOKEN, SUB_TOKEN, LiveApi, service_settings, start_api


def test_health_and_readiness(live_api: LiveApi) -> None:
    with live_api.client(None) as c:
        assert c.get("/healthz").json() == {"status": "ok"}
        ready = c.get("/readyz")
    assert ready.status_code == 200
    body = ready.json()
    assert body["ready"] and body["redis"] and body["models"]
    assert live_api.settings.predictor in body["detail"]
    assert "redis 7." in body["detail"]


def test_redis_version_rule() -> None:
    from api.routers.ops import MIN_REDIS_VERSION, redis_version

    assert redis_version({"redis_version": "7.0.15"}) == (7, 0) >= MIN_REDIS_VERSION
    assert redis_version({"redis_version": "6.2.14"}) < MIN_REDIS_VERSION
    by_node = {"n1:7000": {"redis_version": "7.2.4"}, "n2:7001": {"redis_version": "6.2.0"}}
    assert redis_version(by_node) == (6, 2)  # a cluster is as old as its oldest node


def _ws_close(url: str) -> int:
    import asyncio

    import websockets

    async def go() -> int:
        async with websockets.connect(url) as ws:
            try:
                await asyncio.wait_for(ws.recv(), 15)
            except websockets.ConnectionClosed as closed:
                return closed.rcvd.code
        return -1  # a frame came instead

    return asyncio.run(go())


def test_not_ready_without_models_or_redis(redis_url: str, tmp_path) -> None:
    for settings in (
        service_settings(redis_url, artifacts_dir=tmp_path),  # no detector calibration here
        service_settings("redis://127.0.0.1:1/0"),
    ):  # nothing listens on port 1
        server, thread, url = start_api(settings)
        try:
            import httpx

            r = httpx.get(f"{url}/readyz", timeout=10)
            assert r.status_code == 503 and r.json()["ready"] is False
            assert httpx.get(f"{url}/healthz").status_code == 200
            if settings.redis_url.endswith(":1/0"):
                # a share while Redis is away: 503 with the reason and when to retry, not a bare 500
                share = {"cav_id": "cav-1", "seq": 1, "t": time.time(), "own": {"lat": 41.81, "lon": -72.26}}
                auth = {"Authorization": f"Bearer {CAV_TOKEN}"}
                r = httpx.post(f"{url}/v1/shares", json=share, headers=auth, timeout=30)
                assert r.status_code == 503 and r.headers["retry-after"] == "1"
                assert "storage unavailable" in r.json()["detail"]
                # a subscriber while Redis is away: closed with 1011 and the reason, not left hanging
                # (the alarm hub's first read failed and no hello frame ever came)
                assert _ws_close(url.replace("http://", "ws://") + f"/v1/alarms?token={SUB_TOKEN}") == 1011
        finally:
            server.should_exit = True
            thread.join(timeout=10)


def test_metrics_cover_ingest_streams_and_workers(live_api: LiveApi, worker_thread) -> None:
    body = {
        "cav_id": "cav-1",
        "seq": 1,
        "t": time.time(),
        "own": {"lat": 41.81, "lon": -72.26},  # well inside one region tile
        "sensed": [{"object_id": "o1", "lat": 41.8101, "lon": -72.26}],
    }
    with live_api.client(CAV_TOKEN) as c:
        assert c.post("/v1/shares", json=body).status_code == 202
        deadline = time.monotonic() + 30  # until the worker thread has processed the step (a busy host)
        text = c.get("/metrics").text
        while "hvwatch_worker_region_steps_total 1.0" not in text and time.monotonic() < deadline:
            time.sleep(0.1)
            text = c.get("/metrics").text
    for name in (
        "hvwatch_ingest_requests_total",
        "hvwatch_ingest_messages_total",
        "hvwatch_ingest_observations_total",
        "hvwatch_ingest_seconds_bucket",
        "hvwatch_stream_lag",
        "hvwatch_stream_pending",
        "hvwatch_worker_batch_targets_bucket",
        "hvwatch_worker_inference_seconds_bucket",
        "hvwatch_worker_alarms_total",
        "hvwatch_workers_alive",
        "hvwatch_alarm_stream_length",
    ):
        assert name in text, name
    assert "hvwatch_ingest_observations_total 2.0" in text
    assert "hvwatch_worker_region_steps_total 1.0" in text


def test_unknown_target_is_404_and_tokens_are_checked(live_api: LiveApi) -> None:
    with live_api.client(SUB_TOKEN) as c:
        missing = c.get("/v1/targets/nobody")
    with live_api.client(None) as c:
        anonymous = c.get("/v1/targets/nobody")
    with live_api.client(CAV_TOKEN) as c:
        cav = c.get("/v1/targets/nobody")
    assert missing.status_code == 404 and "nobody" in missing.json()["detail"]
    assert anonymous.status_code == 401 and cav.status_code == 403
    with live_api.client(SUB_TOKEN) as c:  # ids may hold '/' (and the client may escape it or not)
        escaped, plain = c.get("/v1/targets/lane%2F7"), c.get("/v1/targets/lane/7")
    for reply in (escaped, plain):
        assert reply.status_code == 404 and "'lane/7'" in reply.json()["detail"], reply.text
