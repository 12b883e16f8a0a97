"""GET /healthz, /readyz, /metrics and /v1/targets/{id} on a real server."""

from __future__ import annotations

import time

import pytest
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
                share = {"cav_id": "cav-1", "seq": 1, "t": round(time.time(), 1),
                         "own": {"lat": 41.81, "lon": -72.26}}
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
        "t": round(time.time(), 1),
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
        "hvwatch_stream_oldest_age_seconds",
        "hvwatch_worker_batch_seconds_bucket",
    ):
        assert name in text, name
    assert "hvwatch_ingest_observations_total 2.0" in text and "hvwatch_redis_up 1.0" in text
    assert "hvwatch_worker_region_steps_total 1.0" in text


def test_status_says_whether_alarms_are_timely(live_api: LiveApi, worker_thread, redis_url: str) -> None:
    """GET /v1/status: subscriber token; Redis, live workers, the workers' lag in time and backlog."""
    with live_api.client(None) as anonymous, live_api.client(CAV_TOKEN) as cav:
        assert anonymous.get("/v1/status").status_code == 401 and cav.get("/v1/status").status_code == 403
    with live_api.client(SUB_TOKEN) as c:
        deadline = time.monotonic() + 15
        while (body := c.get("/v1/status").json())["workers_alive"] < 1:
            assert time.monotonic() < deadline, body
            time.sleep(0.2)
    assert body["redis"] is True and body["backlog"] == 0 and body["lag_s"] == 0.0
    assert set(body) == {"redis", "redis_full", "workers_alive", "lag_s", "backlog", "shed_steps",
                         "expired_steps", "alarms_retained", "serving", "workers", "workers_agree",
                         "layout_conflict"}
    assert body["redis_full"] is False
    # what a client (the load test) checks its input against: the settings of this API
    s = live_api.settings
    assert body["serving"] == {"scenario": s.scenario, "predictor": s.predictor, "detector": s.detector,
                               "lane_width_m": s.lane_width_m, "max_clock_skew_s": s.max_clock_skew_s,
                               "max_clock_ahead_s": min(s.max_clock_skew_s, s.max_clock_ahead_s),
                               "t_grid_tolerance_s": s.t_grid_tolerance_s}
    server, thread, url = start_api(service_settings("redis://127.0.0.1:1/0"))  # nothing listens there
    try:
        import httpx

        down = httpx.get(f"{url}/v1/status", headers={"Authorization": f"Bearer {SUB_TOKEN}"}, timeout=10)
        assert down.status_code == 200 and down.json()["redis"] is False
    finally:
        server.should_exit = True
        thread.join(timeout=10)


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


def _commit_region(client, settings, region: str, step: int, ids: list[str], track_ids: list[str],
                   alarmed: tuple[str, ...] = ()) -> None:
    """A region's committed state and track blobs, as a worker writes them (no worker needed); the
    targets `alarmed` had an alarm 10 steps before."""
    import numpy as np

    from services import keys
    from services.regions import RegionState, TrackState
    from services.worker import load_models

    _, detector = load_models(settings)
    st = RegionState.empty(detector)
    n = len(ids)
    st.ids, st.det = list(ids), detector.init(n)
    st.det["stat"][:] = np.arange(n) + step / 1000
    st.last_step, st.first_step = np.full(n, step), np.full(n, step - 100)
    st.last_alarm = np.array([step - 10 if t in alarmed else -1 for t in ids], dtype=np.int64)
    st.z_lon, st.z_lat = np.full(n, -72.26), np.full(n, 41.81)
    p = keys.partition_of(region, settings.partitions)
    client.hset(keys.region_state(p, region), mapping={"step": step, "blob": st.to_blob(detector, region)})
    client.zadd(keys.region_index(p), {region: step})
    for target in ids:  # the lookup's index entries, as the commit writes them for targets it saw
        client.set(keys.target_region(p, target), region)
    k = len(track_ids)
    pred = np.column_stack([np.full(k, -72.0), np.full(k, step / 10), np.ones(k), np.ones(k), np.zeros(k)])
    tr = TrackState(list(track_ids), np.zeros(k), np.full(k, step - 1), pred)
    client.set(keys.region_track(p, region), tr.to_blob())


def test_target_lookup_reads_the_freshest_region_that_holds_it(live_api: LiveApi) -> None:
    """Only states whose bytes hold the id are decoded: the id is matched as its JSON string, so an id
    that is a prefix of another ("hv-1" of "hv-10") or holds quotes, backslashes or '/' is found exactly;
    of two regions holding it, the one that processed it last answers, with its own track's prediction."""
    import urllib.parse

    import redis

    settings = live_api.settings
    client = redis.Redis.from_url(settings.redis_url)
    tricky = ['say"hi"', "back\\slash", "lane/7"]
    _commit_region(client, settings, "1000_2000", 500, ["hv-10", "hv-1", *tricky], ["hv-1", *tricky])
    _commit_region(client, settings, "1000_2001", 520, ["hv-1", "other"], ["hv-1"])  # hv-1 moved on
    _commit_region(client, settings, "1000_2002", 530, ["hv-10x"], [])
    with live_api.client(SUB_TOKEN) as c:
        ids = ["hv-1", "hv-10", *tricky]
        views = {t: c.get("/v1/targets/" + urllib.parse.quote(t, safe="")) for t in ids}
        missing = c.get("/v1/targets/hv-")
    assert all(r.status_code == 200 for r in views.values()), {t: r.text for t, r in views.items()}
    hv1 = views["hv-1"].json()
    assert (hv1["region"], hv1["step"], hv1["prediction"]["lat"]) == ("1000_2001", 520, 52.0)
    assert views["hv-10"].json()["region"] == "1000_2000" and views["hv-10"].json()["prediction"] is None
    for t in tricky:
        body = views[t].json()
        assert (body["target_id"], body["region"], body["prediction"]["step"]) == (t, "1000_2000", 501)
    assert missing.status_code == 404


def test_target_lookup_can_be_kept_to_alarmed_targets(api_settings) -> None:
    """Data minimisation (a privacy review: any subscriber could follow any tracked HV's position):
    with targets_lookup 'alarmed' a target without an alarm is the same 404 as an unknown id."""
    import redis

    settings = api_settings.model_copy(update={"targets_lookup": "alarmed"})
    client = redis.Redis.from_url(settings.redis_url)
    _commit_region(client, settings, "1000_2000", 500, ["hv-1", "hv-2"], ["hv-1", "hv-2"], alarmed=("hv-2",))
    server, thread, url = start_api(settings)
    try:
        with LiveApi(url, settings).client(SUB_TOKEN) as c:
            quiet, alarmed, unknown = (c.get(f"/v1/targets/{t}") for t in ("hv-1", "hv-2", "hv-3"))
    finally:
        server.should_exit = True
        thread.join(timeout=10)
    assert alarmed.status_code == 200 and alarmed.json()["last_alarm_step"] == 490, alarmed.text
    assert quiet.status_code == unknown.status_code == 404
    assert quiet.json()["detail"] == unknown.json()["detail"].replace("hv-3", "hv-1")
    assert "with an alarm" in quiet.json()["detail"]


def test_target_lookup_reads_only_the_regions_its_index_names(live_api: LiveApi) -> None:
    """The worker's commits write each seen target's index entry (its region, with a TTL), and a
    lookup reads those entries and the states they name, not every region's state: here one state
    of the 41 regions in Redis (Redis's own command counts say so, once the worker has stopped)."""
    import threading

    import redis
    from service_fleet import build_fleet, messages_at

    from services import keys
    from services.regions import TARGET_INDEX_REFRESH_MS
    from services.worker import Worker

    settings = live_api.settings
    client = redis.Redis.from_url(settings.redis_url)
    for k in range(40):  # other regions, far away, with other targets
        _commit_region(client, settings, f"1200_{2000 + k}", 500, [f"far-{k}"], [])
    fleet = build_fleet(steps=40, abnormal_at=None)
    t0 = round(time.time() - 5.0, 1)
    with live_api.client(CAV_TOKEN) as c:
        for s in range(fleet.x_m.shape[0]):
            assert c.post("/v1/shares:batch", json={"messages": messages_at(fleet, s, t0)}).status_code == 202
    hvs = [t for t, cav in zip(fleet.ids, fleet.is_cav, strict=True) if not cav]
    region = keys.region_of(float(fleet.lat[-1, 0]), float(fleet.lon[-1, 0]), settings.region_deg)
    entry = keys.target_region(keys.partition_of(region, settings.partitions), hvs[0])
    worker = Worker(settings, "index-worker")
    thread = threading.Thread(target=worker.run, daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + 60
        while client.get(entry) is None:
            assert time.monotonic() < deadline, "the worker wrote no index entry"
            time.sleep(0.1)
    finally:
        worker.stop_event.set()
        thread.join(timeout=30)
    assert not thread.is_alive() and client.get(entry) == region.encode()
    ttl_ms = settings.region_data_ttl_s * 1000 + TARGET_INDEX_REFRESH_MS
    assert 0 < client.pttl(entry) <= ttl_ms
    with live_api.client(SUB_TOKEN) as c:
        client.config_resetstat()
        view = c.get(f"/v1/targets/{hvs[0]}")
        stats = client.info("commandstats")
    assert view.status_code == 200 and view.json()["region"] == region, view.text
    assert stats["cmdstat_hmget"]["calls"] == 1 and "cmdstat_zrange" not in stats, stats
    assert stats["cmdstat_get"]["calls"] == settings.partitions + 1  # the entries, then its track


def test_an_unreadable_region_state_is_skipped_not_a_500(live_api: LiveApi) -> None:
    """A region state (or track blob) that does not decode, though its bytes hold the id, is passed
    over: the lookup answers from the other regions, or 404."""
    import redis

    from services import keys

    settings = live_api.settings
    client = redis.Redis.from_url(settings.redis_url)
    _commit_region(client, settings, "1100_2000", 500, ["hv-a", "hv-b"], ["hv-a", "hv-b"])
    _commit_region(client, settings, "1100_2001", 520, ["hv-a"], ["hv-a"])
    for region in ("1100_2001", "1100_2000"):
        p = keys.partition_of(region, settings.partitions)
        blob = client.hget(keys.region_state(p, region), "blob")
        if region == "1100_2001":
            client.hset(keys.region_state(p, region), "blob", blob[:-3])  # truncated, its ids intact
        else:
            client.set(keys.region_track(p, region), b"\x05\x00\x00\x00{bad}")
    with live_api.client(SUB_TOKEN) as c:
        a, b = c.get("/v1/targets/hv-a"), c.get("/v1/targets/hv-b")
    assert a.status_code == 200 and a.json()["region"] == "1100_2000", a.text
    assert b.status_code == 200 and b.json()["prediction"] is None, b.text


def test_metrics_answer_while_redis_is_frozen(tmp_path) -> None:
    """Found by an operability audit: with Redis stopped (SIGSTOP) a scrape waited as long as Redis
    did. Now the Redis-held part is given 2 s; the process's own series come back, and redis_up 0."""
    import signal

    import httpx
    from redis_servers import start_redis_server

    proc, port = start_redis_server(tmp_path)
    server, thread, url = start_api(service_settings(f"redis://127.0.0.1:{port}/0"))
    try:
        assert "hvwatch_redis_up 1.0" in httpx.get(f"{url}/metrics", timeout=10).text
        proc.send_signal(signal.SIGSTOP)
        started = time.monotonic()
        text = httpx.get(f"{url}/metrics", timeout=30).text
        assert time.monotonic() - started < 10
        assert "hvwatch_redis_up 0.0" in text and "hvwatch_ws_subscribers" in text
    finally:
        proc.send_signal(signal.SIGCONT)
        server.should_exit = True
        thread.join(timeout=10)
        proc.terminate()
        proc.wait(10)


def test_refused_share_requests_are_counted_by_status(live_api: LiveApi) -> None:
    """Found by an operability audit: only 202 and 409 were counted; a revoked token (401/403), a bad
    body (422), a wrong content type (415) or an oversized body (413) left no trace in /metrics."""
    import re

    good = {"cav_id": "cav-1", "seq": 1, "t": round(time.time(), 1), "own": {"lat": 41.81, "lon": -72.26}}
    with live_api.client(None) as anonymous:
        anonymous.post("/v1/shares", json=good)
    with live_api.client(SUB_TOKEN) as wrong:
        wrong.post("/v1/shares:batch", json={"messages": [good]})
    with live_api.client(CAV_TOKEN) as c:
        assert c.post("/v1/shares", json=good).status_code == 202
        c.post("/v1/shares", json={**good, "seq": 2, "own": {"lat": 91.0, "lon": 0.0}})
        c.post("/v1/shares", content=b"{}", headers={"content-type": "text/plain"})
        c.post("/v1/shares", content=b"x" * (live_api.settings.max_body_bytes + 1),
               headers={"content-type": "application/json"})
        text = c.get("/metrics").text
    found = re.findall(r'hvwatch_ingest_requests_total\{code="(\d+)",endpoint="([^"]+)"\} (\S+)', text)
    counts = {(endpoint, code): float(n) for code, endpoint, n in found}
    assert counts == {("shares", "401"): 1.0, ("shares:batch", "403"): 1.0, ("shares", "202"): 1.0,
                      ("shares", "422"): 1.0, ("shares", "415"): 1.0, ("shares", "413"): 1.0}, counts


def test_oldest_work_age_is_the_oldest_unacknowledged_entry(redis_url: str) -> None:
    """hvwatch_stream_oldest_age_seconds: pending (delivered, not acknowledged) or not yet delivered,
    whichever is older, by the entries' ids (the server's ms clock); 0 once all are acknowledged."""
    import asyncio

    import redis
    import redis.asyncio as aioredis

    from api.routers.ops import _oldest_work_age_s
    from services import keys

    sync = redis.Redis.from_url(redis_url)
    stream = keys.due_stream(0)
    seconds, micros = sync.time()
    now_ms = seconds * 1000 + micros // 1000
    first = sync.xadd(stream, {"r": "a", "s": 1}, id=f"{now_ms - 5000}-0")
    sync.xadd(stream, {"r": "a", "s": 2}, id=f"{now_ms - 3000}-0")
    sync.xgroup_create(stream, keys.GROUP, id="0")

    def age() -> float:
        async def go() -> float:
            client = aioredis.Redis.from_url(redis_url)
            groups = await client.xinfo_groups(stream)
            ages = await _oldest_work_age_s(client, {0: groups[0]["last-delivered-id"]})
            await client.aclose()
            return ages[0]

        return asyncio.run(go())

    assert age() == pytest.approx(5.0, abs=0.5)  # nothing delivered yet: the oldest waiting
    sync.xreadgroup(keys.GROUP, "w", {stream: ">"}, count=1)
    assert age() == pytest.approx(5.0, abs=0.5)  # now pending
    sync.xack(stream, keys.GROUP, first)
    assert age() == pytest.approx(3.0, abs=0.5)  # the second, not delivered yet
    for _id, _fields in sync.xreadgroup(keys.GROUP, "w", {stream: ">"})[0][1]:
        sync.xack(stream, keys.GROUP, _id)
    assert age() == 0.0


def test_the_api_logs_a_redis_outage_when_it_begins_and_ends(tmp_path, capsys, monkeypatch) -> None:
    """Found by an operability audit: the API logged nothing, so an outage's 503s left no line."""
    import httpx
    from redis_servers import start_redis_server

    import api.app

    monkeypatch.setattr(api.app, "OUTAGE_QUIET_S", 0.5)

    proc, port = start_redis_server(tmp_path)
    server, thread, url = start_api(service_settings(f"redis://127.0.0.1:{port}/0"))
    auth = {"Authorization": f"Bearer {CAV_TOKEN}"}

    def share(seq: int) -> int:
        body = {"cav_id": "cav-1", "seq": seq, "t": round(time.time(), 1),
                "own": {"lat": 41.81, "lon": -72.26}}
        return httpx.post(f"{url}/v1/shares", json=body, headers=auth, timeout=30).status_code

    try:
        assert share(1) == 202
        proc.terminate()
        proc.wait(10)
        assert share(2) == 503 and share(3) == 503
        proc, _ = start_redis_server(tmp_path, port=port)
        deadline = time.monotonic() + 20
        while share(4) != 202:  # the pool reconnects
            assert time.monotonic() < deadline
            time.sleep(0.2)
        time.sleep(0.6)
        assert share(5) == 202  # quiet for OUTAGE_QUIET_S: the outage is over
    finally:
        server.should_exit = True
        thread.join(timeout=10)
        proc.terminate()
        proc.wait(10)
    err = capsys.readouterr().err
    assert "[api " in err and "serving; models:" in err and "stopped" in err
    assert err.count("redis unavailable (") == 1 and err.count("redis reachable again: the outage") == 1, err
    import re

    answered_503 = re.search(r"(\d+) requests answered 503", err)
    assert answered_503 and int(answered_503.group(1)) >= 2, err  # shares 2 and 3, and any retried


def test_a_hung_redis_is_a_503_after_the_timeout_not_a_request_held_for_ever(tmp_path) -> None:
    """A review (a cluster node SIGSTOPped for 3 s) saw shares and /readyz held for as long as it
    hung: the clients set no socket timeout, so how long depended on redis-py's default (5 s in 8.x,
    none before). A command unanswered for HVWATCH_REDIS_TIMEOUT_S is Redis away: a 503 with
    Retry-After, and /readyz not ready."""
    import os
    import signal

    import httpx
    from redis_servers import start_redis_server

    proc, port = start_redis_server(tmp_path)
    server, thread, url = start_api(service_settings(f"redis://127.0.0.1:{port}/0", redis_timeout_s=2.0))
    auth = {"Authorization": f"Bearer {CAV_TOKEN}"}

    def share(seq: int) -> tuple[int, float, dict]:
        body = {"cav_id": "cav-1", "seq": seq, "t": round(time.time(), 1),
                "own": {"lat": 41.81, "lon": -72.26}}
        started = time.monotonic()
        reply = httpx.post(f"{url}/v1/shares", json=body, headers=auth, timeout=60)
        return reply.status_code, time.monotonic() - started, dict(reply.headers)

    try:
        assert share(1)[0] == 202
        os.kill(proc.pid, signal.SIGSTOP)
        status, took_s, headers = share(2)
        assert status == 503 and headers["retry-after"] == "1" and 1.5 < took_s < 4  # redis-py 8: 5 s
        started = time.monotonic()
        assert httpx.get(f"{url}/readyz", timeout=60).status_code == 503
        assert time.monotonic() - started < 4
        os.kill(proc.pid, signal.SIGCONT)
        deadline = time.monotonic() + 20
        while share(3)[0] != 202:  # the same request again, once Redis answers
            assert time.monotonic() < deadline
            time.sleep(0.2)
    finally:
        os.kill(proc.pid, signal.SIGCONT)
        server.should_exit = True
        thread.join(timeout=10)
        proc.terminate()
        proc.wait(10)


def test_a_flapping_redis_is_one_outage_not_a_line_per_request(monkeypatch, capsys) -> None:
    """Found by a review: a partial outage (a cluster node down, a full pool) alternates 503s and
    202s, and each pair was an outage's begin and end line: thousands a second at fleet rates."""
    import api.app
    from api.app import RedisOutage

    monkeypatch.setattr(api.app, "OUTAGE_QUIET_S", 0.3)
    outage = RedisOutage()
    for _ in range(50):
        outage.failed(ConnectionError("pool full"))
        outage.answered()
    time.sleep(0.35)
    outage.answered()
    outage.answered()
    err = capsys.readouterr().err
    assert err.count("redis unavailable") == 1 and err.count("reachable again") == 1, err
    assert "50 requests answered 503" in err
    # one 503, then nothing until Redis is back 0.5 s later (a hung Redis: one request waited out the
    # timeout): the latest 503 alone made it "0.0 s"
    outage.failed(TimeoutError("hung"))
    time.sleep(0.5)
    outage.answered()
    time.sleep(0.35)
    outage.answered()
    assert "the outage lasted 0.5 s, 1 requests answered 503" in capsys.readouterr().err


def test_status_and_metrics_count_due_work_no_worker_has_read(live_api: LiveApi) -> None:
    """Found by an SRE review: before any worker made the consumer group of a due stream (a first
    deploy, a flushed or restarted Redis while the workers crash-loop), /v1/status said backlog 0 and
    lag 0 and /metrics had no stream series while 20 steps waited. Every entry of such a stream
    waits: its length is the backlog, its oldest entry the lag."""
    import re

    import redis

    from services import keys

    sync = redis.Redis.from_url(live_api.settings.redis_url)
    t0 = round(time.time() - 5.0, 1)
    with live_api.client(CAV_TOKEN) as c:
        for i in range(20):  # one CAV, 20 successive 10 Hz steps of one region: 20 due entries
            body = {"cav_id": "cav-1", "seq": i + 1, "t": round(t0 + i / 10, 1),
                    "own": {"lat": 41.81, "lon": -72.26}}
            assert c.post("/v1/shares", json=body).status_code == 202
    partitions = range(live_api.settings.partitions)
    lengths = {p: sync.xlen(keys.due_stream(p)) for p in partitions}
    busy = next(p for p, n in lengths.items() if n)
    assert lengths[busy] == 20 and not sync.exists(*[keys.due_stream(p) for p in partitions if p != busy])
    # a quiet partition whose one entry (5 s old by the server's clock) no worker read
    quiet = (busy + 1) % live_api.settings.partitions
    seconds, micros = sync.time()
    sync.xadd(keys.due_stream(quiet), {"r": "a", "s": 1}, id=f"{seconds * 1000 + micros // 1000 - 5000}-0")
    assert not sync.xinfo_groups(keys.due_stream(busy)) and not sync.xinfo_groups(keys.due_stream(quiet))

    with live_api.client(SUB_TOKEN) as c:
        status = c.get("/v1/status").json()
        text = c.get("/metrics").text
    assert status["backlog"] == 21 and status["lag_s"] >= 5.0, status

    def series(name: str) -> dict[int, float]:
        found = re.findall(rf'^{name}\{{partition="(\d+)"\}} (\S+)$', text, re.MULTILINE)
        return {int(p): float(v) for p, v in found}

    assert series("hvwatch_stream_lag") == {busy: 20.0, quiet: 1.0}
    assert series("hvwatch_stream_pending") == {busy: 0.0, quiet: 0.0}
    ages = series("hvwatch_stream_oldest_age_seconds")
    assert set(ages) == {busy, quiet} and ages[quiet] >= 5.0


def test_a_full_redis_is_not_ready(tmp_path) -> None:
    """Found by an SRE review: with Redis at maxmemory (noeviction) every share was answered 503
    (OutOfMemoryError) while /readyz said ready and nothing in /v1/status or /metrics told it. Its
    own redis-server, filled to 4 MiB over a maxmemory set below what it holds."""
    import httpx
    import redis
    from redis_servers import start_redis_server

    proc, port = start_redis_server(tmp_path, "--maxmemory-policy", "noeviction")
    server, thread, url = start_api(service_settings(f"redis://127.0.0.1:{port}/0"))
    sync = redis.Redis(port=port)
    subscriber = {"Authorization": f"Bearer {SUB_TOKEN}"}
    share = {"cav_id": "cav-1", "seq": 1, "t": round(time.time(), 1), "own": {"lat": 41.81, "lon": -72.26}}
    try:
        for i in range(8):
            sync.set(f"filler:{i}", b"x" * 2**20)
        sync.config_set("maxmemory", int(sync.info("memory")["used_memory"]) - 4 * 2**20)
        refused = httpx.post(f"{url}/v1/shares", json=share, timeout=30,
                             headers={"Authorization": f"Bearer {CAV_TOKEN}"})
        assert refused.status_code == 503 and "OutOfMemoryError" in refused.text, refused.text
        ready = httpx.get(f"{url}/readyz", timeout=10)
        assert ready.status_code == 503, ready.text
        body = ready.json()
        assert body["ready"] is False and body["redis"] is False and body["models"] is True
        assert "maxmemory" in body["detail"] and "noeviction" in body["detail"], body
        status = httpx.get(f"{url}/v1/status", headers=subscriber, timeout=10).json()
        assert status["redis"] is True and status["redis_full"] is True, status
        assert "hvwatch_redis_full 1.0" in httpx.get(f"{url}/metrics", timeout=10).text

        sync.delete(*[f"filler:{i}" for i in range(8)])  # memory freed (the TTLs' work): ready again
        assert httpx.get(f"{url}/readyz", timeout=10).status_code == 200
        assert httpx.get(f"{url}/v1/status", headers=subscriber, timeout=10).json()["redis_full"] is False
        assert "hvwatch_redis_full 0.0" in httpx.get(f"{url}/metrics", timeout=10).text
    finally:
        server.should_exit = True
        thread.join(timeout=10)
        sync.close()
        proc.terminate()
        proc.wait(10)
