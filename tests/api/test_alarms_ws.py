"""WS /v1/alarms with a real websockets client: end to end, resume with since, filters, auth, slow readers."""

from __future__ import annotations

import asyncio
import json
import threading
import time

import httpx
import pytest
import redis as redis_sync
import websockets
from service_fleet import build_fleet, messages_at
from service_live import CAV_TOKEN, SUB_TOKEN, LiveApi, publish, service_settings, start_api

from services import keys


async def collect(url: str, want: int, timeout_s: float = 20.0) -> tuple[dict, list[dict]]:
    frames: list[dict] = []
    async with websockets.connect(url) as ws:
        hello = json.loads(await asyncio.wait_for(ws.recv(), timeout_s))
        while len(frames) < want:
            frames.append(json.loads(await asyncio.wait_for(ws.recv(), timeout_s)))
    return hello, frames


def test_an_abnormal_track_raises_an_alarm_over_the_socket(live_api: LiveApi, worker_thread) -> None:
    fleet = build_fleet(steps=110, abnormal_at=60)
    t0 = round(time.time() - 12.0, 1)  # 11 s of steps posted within a second: all in the past, none ahead
    got: list[dict] = []
    subscribed = threading.Event()

    async def listen() -> None:
        url = f"{live_api.ws_url}/v1/alarms?token={SUB_TOKEN}&targets=hv-0,hv-1"
        async with websockets.connect(url) as ws:
            hello = json.loads(await ws.recv())
            assert hello["type"] == "hello"
            subscribed.set()
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:
                try:
                    frame = json.loads(await asyncio.wait_for(ws.recv(), 1.0))
                except TimeoutError:
                    continue
                got.append(frame)
                if frame["target_id"] == "hv-0" and frame["step"] >= round(t0 * 10) + fleet.switch_step:
                    return

    listener = threading.Thread(target=lambda: asyncio.run(listen()), daemon=True)
    listener.start()
    assert subscribed.wait(10)
    with live_api.client() as c:
        for s in range(fleet.x_m.shape[0]):
            r = c.post("/v1/shares:batch", json={"messages": messages_at(fleet, s, t0)})
            assert r.status_code == 202, r.text
            time.sleep(0.005)
    listener.join(60)
    assert got, "no alarm arrived"
    alarm = got[-1]
    assert alarm["type"] == "alarm" and alarm["target_id"] == "hv-0"
    assert alarm["step"] - round(t0 * 10) >= fleet.switch_step  # not before the switch
    assert alarm["statistic"] >= alarm["threshold"]
    assert {f["target_id"] for f in got} <= {"hv-0", "hv-1"}
    assert alarm["emitted_ms"] >= alarm["obs_ms"]
    # the target view shows what the worker knows
    with live_api.client(SUB_TOKEN) as c:
        view = c.get("/v1/targets/hv-0")
    assert view.status_code == 200
    body = view.json()
    assert body["target_id"] == "hv-0" and body["n_samples"] > 0 and body["last_alarm_step"] is not None
    assert body["prediction"] is not None and abs(body["prediction"]["lat"] - body["lat"]) < 0.001


def test_since_resumes_with_no_gap_and_no_duplicate(live_api: LiveApi) -> None:
    ids = publish(live_api.settings.redis_url, 50)
    since = ids[19]

    async def go() -> tuple[dict, list[dict]]:
        url = f"{live_api.ws_url}/v1/alarms?token={SUB_TOKEN}&since={since}"
        async with websockets.connect(url) as ws:
            hello = json.loads(await ws.recv())
            frames = [json.loads(await ws.recv()) for _ in range(30)]
            later = await asyncio.to_thread(publish, live_api.settings.redis_url, 10)
            frames += [json.loads(await asyncio.wait_for(ws.recv(), 10)) for _ in range(10)]
            return hello, frames + [{"later": later}]

    hello, frames = asyncio.run(go())
    later = frames.pop()["later"]
    assert hello == {"type": "hello", "since": since, "oldest_id": ids[0], "resume_id": ids[-1], "gap": False}
    assert [f["id"] for f in frames] == ids[20:] + later


@pytest.mark.parametrize("stream_before", [False, True])
def test_a_subscriber_that_got_no_alarm_resumes_from_the_hellos_resume_id(live_api: LiveApi,
                                                                          stream_before: bool) -> None:
    """Found in a real browser: a page that received no alarm had no id to resume from, so alarms
    raised while it was disconnected were missed. The hello's `resume_id` is one: with or without a
    stream yet, a connection with since=resume_id gets every alarm published after the first, and
    no gap."""
    before = publish(live_api.settings.redis_url, 3) if stream_before else []

    async def hello_of(since: str | None) -> tuple[dict, list[dict]]:
        query = f"&since={since}" if since else ""
        async with websockets.connect(f"{live_api.ws_url}/v1/alarms?token={SUB_TOKEN}{query}") as ws:
            hello = json.loads(await ws.recv())
            frames = [json.loads(await asyncio.wait_for(ws.recv(), 10)) for _ in range(4)] if since else []
            return hello, frames

    first, _ = asyncio.run(hello_of(None))
    assert first["resume_id"] == (before[-1] if before else first["resume_id"])
    meanwhile = publish(live_api.settings.redis_url, 4)  # while no one is connected
    second, frames = asyncio.run(hello_of(first["resume_id"]))
    assert [f["id"] for f in frames] == meanwhile and second["gap"] is False


def test_since_reports_a_gap_when_alarms_after_it_were_trimmed(live_api: LiveApi) -> None:
    """The capped stream trims its oldest alarms (by length, or by age in the worker's script); Redis's
    max-deleted-entry-id does not move on a trim, so a resume from a trimmed id must still say `gap`."""
    import redis

    ids = publish(live_api.settings.redis_url, 300)
    redis.Redis.from_url(live_api.settings.redis_url).xtrim(keys.ALARMS, maxlen=100, approximate=False)

    async def hello_for(since: str) -> dict:
        async with websockets.connect(f"{live_api.ws_url}/v1/alarms?token={SUB_TOKEN}&since={since}") as ws:
            return json.loads(await ws.recv())

    trimmed, kept = asyncio.run(hello_for(ids[10])), asyncio.run(hello_for(ids[250]))
    assert trimmed["gap"] is True and trimmed["oldest_id"] == ids[200]
    assert kept["gap"] is False  # everything after ids[250] is still there


def test_since_reports_a_gap_when_the_stream_was_made_anew(tmp_path) -> None:
    """A page that resumes across a restarted Redis (no persistence: the alarm stream starts anew)
    holds an id of the old stream; what that stream held after it is gone, so `gap` (it said no gap),
    before the new stream's first alarm as after it. A real restart: a `since` older than the
    server's start is what tells it from a `since` older than a stream's first alarm."""
    import redis
    from redis_servers import start_redis_server

    proc, port = start_redis_server(tmp_path)
    redis_url = f"redis://127.0.0.1:{port}/0"
    server, thread, url = start_api(service_settings(redis_url))
    ws_url = url.replace("http://", "ws://")

    async def hello_for(since: str) -> dict:
        async with websockets.connect(f"{ws_url}/v1/alarms?token={SUB_TOKEN}&since={since}") as ws:
            return json.loads(await ws.recv())

    try:
        old = publish(redis_url, 5)
        assert asyncio.run(hello_for(old[2]))["gap"] is False  # the same stream: all kept
        proc.terminate()
        proc.wait(10)
        proc, _ = start_redis_server(tmp_path, port=port)
        deadline = time.monotonic() + 20
        while httpx.get(f"{url}/readyz", timeout=10).status_code != 200:  # the pool reconnects
            assert time.monotonic() < deadline
            time.sleep(0.2)
        assert asyncio.run(hello_for(old[2]))["gap"] is True  # no alarm in the new stream yet
        new = publish(redis_url, 3)
        assert asyncio.run(hello_for(old[2]))["gap"] is True  # older than the new stream's first
        ahead = f"{int(new[-1].split('-')[0]) + 10_000}-0"  # within the minute a since may be ahead
        assert asyncio.run(hello_for(ahead))["gap"] is True  # newer than any id it made
        assert asyncio.run(hello_for(new[0]))["gap"] is False
        assert asyncio.run(hello_for("0-0"))["gap"] is False  # everything the new stream holds
    finally:
        server.should_exit = True
        thread.join(timeout=10)
        proc.terminate()
        proc.wait(10)
        redis.Redis(port=port).close()


def test_since_before_the_first_alarm_of_a_stream_never_trimmed_is_no_gap(live_api: LiveApi) -> None:
    """Found by an SRE review: the load test subscribes with `since` = the moment before its run, so
    older than the stream's first alarm, and every clean run was told `gap` (trimmed_before_read: 1)
    though nothing was lost. The alarms are dated 10 s ahead of the server's clock, `since` just
    before them: a `since` well after the server started, older than a stream that never trimmed."""
    import redis

    client = redis.Redis.from_url(live_api.settings.redis_url)
    seconds, _micros = client.time()
    ahead_ms = (seconds + 10) * 1000
    ids = [client.xadd(keys.ALARMS, {"target_id": "t1", "step": i}, id=f"{ahead_ms + i}-0").decode()
           for i in range(1, 4)]
    since = f"{ahead_ms}-0"

    async def go() -> tuple[dict, list[dict]]:
        async with websockets.connect(f"{live_api.ws_url}/v1/alarms?token={SUB_TOKEN}&since={since}") as ws:
            hello = json.loads(await ws.recv())
            return hello, [json.loads(await asyncio.wait_for(ws.recv(), 10)) for _ in ids]

    hello, frames = asyncio.run(go())
    assert hello == {"type": "hello", "since": since, "oldest_id": ids[0], "resume_id": ids[-1], "gap": False}
    assert [f["id"] for f in frames] == ids


def test_the_gap_rule_on_what_redis_7_records(redis_url: str) -> None:
    """`alarms_lost_after` on real XINFO STREAM replies: Redis 7.0 moves max-deleted-entry-id on XDEL
    only; a trim leaves entries-added over length (and no id of what it trimmed)."""
    import redis

    from api.routers.alarms import alarms_lost_after

    client = redis.Redis.from_url(redis_url)
    ids = [client.xadd(keys.ALARMS, {"n": i}, id=f"{1000 + i}-0").decode() for i in range(10)]
    started_ms = 500  # the server started before every id here

    def gap(since: str) -> bool:
        oldest = client.xrange(keys.ALARMS, count=1)
        info = client.xinfo_stream(keys.ALARMS) if client.exists(keys.ALARMS) else None
        return alarms_lost_after(since, oldest[0][0].decode() if oldest else None, info, started_ms)

    assert not gap("900-0") and not gap("0-0") and not gap(ids[4])  # never trimmed: nothing lost
    assert gap("400-0")  # older than the server's start: the stream may have been made anew since
    assert gap("2000-0")  # newer than any id the stream made: from another stream
    client.xdel(keys.ALARMS, ids[6])
    assert client.xinfo_stream(keys.ALARMS)["max-deleted-entry-id"] == ids[6].encode()
    assert gap(ids[5]) and not gap(ids[6]) and not gap(ids[8])  # deleted after since, or not
    client.xtrim(keys.ALARMS, minid=ids[3])  # ids[0..2] trimmed: max-deleted-entry-id stays ids[6]
    assert client.xinfo_stream(keys.ALARMS)["max-deleted-entry-id"] == ids[6].encode()
    assert gap(ids[1]) and gap("900-0") and gap("0-0")  # trimmed past since
    assert gap(ids[2])  # nothing after it was trimmed, but Redis keeps no id of what was: said a gap
    assert gap(ids[3]) and not gap(ids[6]) and not gap(ids[7])  # ids[6] deleted after ids[3] only
    client.delete(keys.ALARMS)  # no stream: lost only if since predates the server
    assert gap("400-0") and not gap("900-0") and not gap("0-0")


def test_since_while_alarms_keep_coming(live_api: LiveApi) -> None:
    """Alarms published during the backlog read are delivered exactly once, in order."""
    first = publish(live_api.settings.redis_url, 200)
    stop = threading.Event()
    extra: list[str] = []

    def keep_publishing() -> None:
        while not stop.is_set() and len(extra) < 300:
            extra.extend(publish(live_api.settings.redis_url, 5))
            time.sleep(0.002)

    pub = threading.Thread(target=keep_publishing)
    pub.start()
    try:
        hello, frames = asyncio.run(collect(f"{live_api.ws_url}/v1/alarms?token={SUB_TOKEN}&since=0", 500))
    finally:
        stop.set()
        pub.join()
    assert hello["since"] == "0-0"
    assert [f["id"] for f in frames] == (first + extra)[:500]


def test_no_alarm_up_to_since_is_sent_even_live(live_api: LiveApi) -> None:
    """A since a little ahead of the stream (a clock, a copied id): the live alarms below it were
    delivered, while a reconnect with the same since did not replay them."""
    url = live_api.settings.redis_url
    client = redis_sync.Redis.from_url(url)
    seconds, _ = client.time()
    since_ms = seconds * 1000 + 20_000  # within the minute a since may be ahead of Redis's clock

    async def go() -> list[dict]:
        query = f"token={SUB_TOKEN}&since={since_ms}-0"
        async with websockets.connect(f"{live_api.ws_url}/v1/alarms?{query}") as ws:
            hello = json.loads(await asyncio.wait_for(ws.recv(), 10))
            assert hello["since"] == f"{since_ms}-0"
            await asyncio.sleep(0.3)  # subscribed
            publish(url, 3)  # ids now: below since
            fields = {k.decode(): v for k, v in client.xrange(keys.ALARMS, count=1)[0][1].items()}
            client.xadd(keys.ALARMS, fields, id=f"{since_ms}-1")  # after since
            return [json.loads(await asyncio.wait_for(ws.recv(), 10))]

    (frame,) = asyncio.run(go())
    assert frame["id"] == f"{since_ms}-1"


def test_filters_by_target_and_bbox(live_api: LiveApi) -> None:
    url = live_api.settings.redis_url
    publish(url, 3, target="a", lon=-72.25, lat=41.80)
    publish(url, 3, target="b", lon=10.0, lat=50.0)
    publish(url, 3, target="c", lon=-72.26, lat=41.81)
    publish(url, 3, target="d", lon=179.99, lat=-17.0)  # Fiji, on both sides of the antimeridian
    publish(url, 3, target="e", lon=-179.99, lat=-17.0)
    base = f"{live_api.ws_url}/v1/alarms?token={SUB_TOKEN}&since=0"
    _, by_target = asyncio.run(collect(f"{base}&targets=b,zzz", 3))
    _, by_box = asyncio.run(collect(f"{base}&bbox=-73,41,-72,42", 6))
    # min_lon > max_lon: a box across the antimeridian (GeoJSON's convention)
    _, across = asyncio.run(collect(f"{base}&bbox=179.9,-17.5,-179.9,-16.5", 6))
    assert {f["target_id"] for f in by_target} == {"b"}
    assert [f["target_id"] for f in by_box] == ["a"] * 3 + ["c"] * 3
    assert [f["target_id"] for f in across] == ["d"] * 3 + ["e"] * 3


@pytest.mark.parametrize(
    ("query", "code"),
    [
        ("", 4401),
        ("?token=wrong", 4403),
        (f"?token={CAV_TOKEN}", 4403),
        (f"?token={SUB_TOKEN}&bbox=1,2,3", 1008),
        (f"?token={SUB_TOKEN}&bbox=-181,2,3,4", 1008),
        (f"?token={SUB_TOKEN}&since=yesterday", 1008),
        # each of these was accepted: the wrong filter, or a hello and then 1011 from Redis
        (f"?token={SUB_TOKEN}&since=123%0A", 1008),  # a trailing newline
        (f"?token={SUB_TOKEN}&since=%D9%A1%D9%A2", 1008),  # Arabic-Indic digits
        (f"?token={SUB_TOKEN}&since=99999999999999999999", 1008),  # beyond 64 bits
        (f"?token={SUB_TOKEN}&targets=,", 1008),  # an empty id: a filter matching nothing
        (f"?token={SUB_TOKEN}&targets=o5&targets=o9", 1008),  # repeated: only the last one held
        (f"?token={SUB_TOKEN}&targets=o%205", 1008),  # not an id
        (f"?token={SUB_TOKEN}&bbox=1_0,2,3,4", 1008),  # Python's float() reads 10
        (f"?token={SUB_TOKEN}&target=o5", 1008),  # a typo would subscribe to every alarm
        # the largest id: Redis refuses an interval after it (1011 "unavailable", a reconnect loop)
        (f"?token={SUB_TOKEN}&since=18446744073709551615-18446744073709551615", 1008),
        # a time in seconds (an id of 1970: every retained alarm replayed, gap: true) or in us (years
        # ahead: every alarm held back until the clock got there)
        (f"?token={SUB_TOKEN}&since=1766600000", 1008),
        (f"?token={SUB_TOKEN}&since={int(time.time() * 1e6)}-0", 1008),
    ],
)
def test_refusals_have_clear_close_codes(live_api: LiveApi, query: str, code: int) -> None:
    async def go() -> int:
        async with websockets.connect(f"{live_api.ws_url}/v1/alarms{query}") as ws:
            with pytest.raises(websockets.ConnectionClosed) as info:
                await asyncio.wait_for(ws.recv(), 10)
            return info.value.rcvd.code

    assert asyncio.run(go()) == code
    reason = {4401: "no_token", 4403: "bad_token", 1008: "bad_filter"}[code]
    with live_api.client(None) as c:  # counted by reason (the audit found refusals uncounted)
        assert f'hvwatch_ws_refused_total{{reason="{reason}"}} 1.0' in c.get("/metrics").text


def test_token_in_the_authorization_header(live_api: LiveApi) -> None:
    publish(live_api.settings.redis_url, 2)

    async def go() -> list[dict]:
        async with websockets.connect(
            f"{live_api.ws_url}/v1/alarms?since=0",
            additional_headers={"Authorization": f"Bearer {SUB_TOKEN}"},
        ) as ws:
            return [json.loads(await asyncio.wait_for(ws.recv(), 10)) for _ in range(3)]

    frames = asyncio.run(go())
    assert frames[0]["type"] == "hello" and [f["type"] for f in frames[1:]] == ["alarm", "alarm"]


def test_a_deployment_can_refuse_the_token_in_the_url(redis_url: str) -> None:
    """URLs end up in access logs: with HVWATCH_WS_QUERY_TOKEN=0 a token there is refused, even a
    valid one, with a reason saying where to put it; the header and the subprotocol still serve."""
    settings = service_settings(redis_url, ws_query_token=False)
    server, thread, url = start_api(settings)
    ws_url = "ws://" + url[len("http://"):] + "/v1/alarms"
    try:
        async def go(query: str = "", **options) -> int | str:
            async with websockets.connect(ws_url + query, **options) as ws:
                try:
                    return json.loads(await asyncio.wait_for(ws.recv(), 10))["type"]
                except websockets.ConnectionClosed as exc:
                    return f"{exc.rcvd.code} {exc.rcvd.reason}"

        refused = asyncio.run(go(f"?token={SUB_TOKEN}"))
        assert refused == ("4401 no token in the URL here: send it as Authorization: Bearer or the "
                           "subprotocol bearer.<token>")
        assert asyncio.run(go(additional_headers={"Authorization": f"Bearer {SUB_TOKEN}"})) == "hello"
        assert asyncio.run(go(subprotocols=["hvwatch.v1", f"bearer.{SUB_TOKEN}"])) == "hello"
        metrics = httpx.get(f"{url}/metrics").text
        assert 'hvwatch_ws_refused_total{reason="query_token"} 1.0' in metrics
    finally:
        server.should_exit = True
        thread.join(timeout=10)


def test_a_slow_subscriber_is_closed_and_ingestion_goes_on(redis_url: str) -> None:
    settings = service_settings(redis_url, ws_queue_max=20)
    server, thread, url = start_api(settings)
    ws_url = "ws://" + url[len("http://") :]
    try:

        async def go() -> tuple[int, int]:
            # a reader that never reads: its socket buffers fill, then its queue, then it is closed
            async with websockets.connect(f"{ws_url}/v1/alarms?token={SUB_TOKEN}", max_queue=4) as ws:
                await asyncio.sleep(0.3)
                # ingestion goes on: every post answered (a loop held by the slow reader times them out)
                async with httpx.AsyncClient(
                    base_url=url, headers={"Authorization": f"Bearer {CAV_TOKEN}"}, timeout=10.0
                ) as c:
                    for round_ in range(30):
                        await asyncio.to_thread(publish, redis_url, 2000)
                        body = {
                            "cav_id": "cav-1",
                            "seq": round_,
                            "t": round(time.time(), 1),
                            "own": {"lat": 41.8, "lon": -72.25},
                            "sensed": [],
                        }
                        r = await c.post("/v1/shares", json=body)
                        assert r.status_code == 202
                received = 0
                try:
                    while True:
                        await asyncio.wait_for(ws.recv(), 10)
                        received += 1
                except websockets.ConnectionClosed as exc:
                    return exc.rcvd.code, received

        code, received = asyncio.run(go())
        assert code == 1013
        assert received < 60_000
    finally:
        server.should_exit = True
        thread.join(timeout=10)


def test_the_token_can_ride_as_a_subprotocol(live_api: LiveApi) -> None:
    """What a browser can send instead of a query parameter: `hvwatch.v1, bearer.<token>`; the
    server selects `hvwatch.v1` (a browser drops a socket whose offered protocols got no answer)."""
    url = f"{live_api.ws_url}/v1/alarms"

    async def go(token: str) -> tuple[str | None, dict | int]:
        async with websockets.connect(url, subprotocols=["hvwatch.v1", f"bearer.{token}"]) as ws:
            try:
                return ws.subprotocol, json.loads(await asyncio.wait_for(ws.recv(), 10))
            except websockets.ConnectionClosed as exc:
                return ws.subprotocol, exc.rcvd.code

    chosen, hello = asyncio.run(go(SUB_TOKEN))
    assert chosen == "hvwatch.v1" and hello["type"] == "hello"
    assert asyncio.run(go("not-a-subscriber")) == ("hvwatch.v1", 4403)


def test_subscribers_beyond_the_cap_are_told_to_try_later(redis_url: str) -> None:
    """Each subscriber costs every alarm a filter check: past `ws_max_subscribers` a new one is closed
    with 1013 and a reason, and the ones connected keep their alarms."""
    server, thread, url = start_api(service_settings(redis_url, ws_max_subscribers=2))
    ws_url = "ws://" + url[len("http://"):] + f"/v1/alarms?token={SUB_TOKEN}"
    try:
        async def go() -> tuple[int, str, bool]:
            async with websockets.connect(ws_url) as first, websockets.connect(ws_url) as second:
                await first.recv(), await second.recv()  # their hellos: both subscribed
                async with websockets.connect(ws_url) as third:
                    try:
                        await asyncio.wait_for(third.recv(), 10)
                        return -1, "", False
                    except websockets.ConnectionClosed as exc:
                        closed = (exc.rcvd.code, exc.rcvd.reason)
                (alarm_id,) = await asyncio.to_thread(publish, redis_url, 1)
                frame = json.loads(await asyncio.wait_for(first.recv(), 10))
                return closed[0], closed[1], frame["id"] == alarm_id

        code, reason, first_got_it = asyncio.run(go())
        assert code == 1013 and "HVWATCH_WS_MAX_SUBSCRIBERS" in reason and first_got_it
        import httpx

        assert 'hvwatch_ws_refused_total{reason="full"} 1.0' in httpx.get(f"{url}/metrics", timeout=10).text
    finally:
        server.should_exit = True
        thread.join(timeout=10)


def test_subscribers_connecting_at_the_same_moment_do_not_pass_the_cap_together(redis_url: str) -> None:
    """12 connections opened at once against a cap of 3: exactly 3 get their hello, 9 are closed
    with 1013 (before: the count came before an await, and all 12 passed it)."""
    server, thread, url = start_api(service_settings(redis_url, ws_max_subscribers=3))
    ws_url = "ws://" + url[len("http://"):] + f"/v1/alarms?token={SUB_TOKEN}"
    try:
        async def first_frame(ws) -> str:
            try:
                return json.loads(await asyncio.wait_for(ws.recv(), 10))["type"]
            except websockets.ConnectionClosed as exc:
                return str(exc.rcvd.code)

        async def go() -> list[str]:
            sockets = await asyncio.gather(*(websockets.connect(ws_url) for _ in range(12)))
            try:
                return await asyncio.gather(*(first_frame(ws) for ws in sockets))
            finally:
                await asyncio.gather(*(ws.close() for ws in sockets))

        outcomes = asyncio.run(go())
        assert sorted(outcomes) == ["1013"] * 9 + ["hello"] * 3, outcomes
    finally:
        server.should_exit = True
        thread.join(timeout=10)


def test_the_bbox_refusal_reason_fits_a_close_frame(live_api: LiveApi) -> None:
    """A close reason holds 123 bytes: the bbox rule's whole sentence arrives (it was cut mid-word)."""
    async def go() -> str:
        url = f"{live_api.ws_url}/v1/alarms?token={SUB_TOKEN}&bbox=-73,42,-72,41"  # min_lat > max_lat
        async with websockets.connect(url) as ws:
            with pytest.raises(websockets.ConnectionClosed) as info:
                await asyncio.wait_for(ws.recv(), 10)
            return info.value.rcvd.reason

    assert asyncio.run(go()).endswith("(min_lon > max_lon: across the antimeridian)")

