"""POST /v1/shares and /v1/shares:batch on a real uvicorn server and Redis: every validation case."""

from __future__ import annotations

import time
from collections.abc import Iterator

import httpx
import orjson
import pytest
import redis
from service_live import CAV_TOKEN, SUB_TOKEN, LiveApi, service_settings, start_api

from services import keys

PAST_OWN = {"lat": 41.8, "lon": -72.2}


def message(seq: int = 1, t: float | None = None, **extra) -> dict:
    body = {
        "cav_id": "cav-17",
        "seq": seq,
        "t": round(time.time(), 1) if t is None else t,
        "own": {"lat": 41.8077, "lon": -72.2540},
        "sensed": [{"object_id": "o5", "lat": 41.8079, "lon": -72.2538, "sd_m": 0.3}],
    }
    body.update(extra)
    return body


def dbsize(api: LiveApi) -> int:
    return redis.Redis.from_url(api.settings.redis_url).dbsize()


def test_accepts_and_stores(live_api: LiveApi) -> None:
    with live_api.client() as c:
        r = c.post("/v1/shares", json=message())
    assert r.status_code == 202
    assert r.json() == {"cav_id": "cav-17", "seq": 1, "status": "accepted", "observations": 2,
                        "late_samples": 0}
    client = redis.Redis.from_url(live_api.settings.redis_url)
    obs = [k for k in client.keys("hv:*:obs:*")]
    assert len(obs) == 1 and client.llen(obs[0]) == 1
    assert sum(client.xlen(keys.due_stream(p)) for p in range(live_api.settings.partitions)) == 1


def test_replay_is_acknowledged_not_applied_twice(live_api: LiveApi) -> None:
    now = round(time.time(), 1)  # both messages on one 10 Hz step
    body = message(seq=42, t=now)
    with live_api.client() as c:
        first = c.post("/v1/shares", json=body)
        again = c.post("/v1/shares", json=body)
        batch = c.post("/v1/shares:batch", json={"messages": [body, message(seq=43, t=now)]})
    assert first.json()["status"] == "accepted"
    assert again.status_code == 202 and again.json()["status"] == "duplicate"
    assert again.json()["observations"] == 0
    assert batch.status_code == 202
    assert batch.json()["accepted"] == 1 and batch.json()["duplicates"] == 1
    client = redis.Redis.from_url(live_api.settings.redis_url)
    (obs,) = client.keys("hv:*:obs:*")
    assert client.llen(obs) == 2  # seq 42 once, seq 43 once


def test_a_reused_seq_with_other_content_is_a_conflict_not_a_duplicate(live_api: LiveApi) -> None:
    now = round(time.time(), 1)
    first = message(seq=7, t=now)
    moved = message(seq=7, t=now, own={"lat": 41.8077, "lon": -72.25401})  # a CAV restarted at seq 7
    with live_api.client() as c:
        assert c.post("/v1/shares", json=first).json()["status"] == "accepted"
        single = c.post("/v1/shares", json=moved)
        batch = c.post("/v1/shares:batch", json={"messages": [moved, message(seq=8, t=now)]})
        retry = c.post("/v1/shares", json=first)
    assert single.status_code == 409 and "other content" in single.json()["detail"], single.text
    assert batch.status_code == 202, batch.text
    counts = batch.json()
    assert (counts["conflicts"], counts["accepted"], counts["duplicates"]) == (1, 1, 0)
    assert [r["status"] for r in batch.json()["results"]] == ["conflict", "accepted"]
    assert retry.status_code == 202 and retry.json()["status"] == "duplicate"  # the same content is a retry
    client = redis.Redis.from_url(live_api.settings.redis_url)
    (obs,) = client.keys("hv:*:obs:*")
    assert client.llen(obs) == 2  # seq 7 (first content) once, seq 8 once


def test_a_batch_holding_one_seq_twice_is_422(live_api: LiveApi) -> None:
    with live_api.client() as c:
        r = c.post("/v1/shares:batch", json={"messages": [message(seq=5), message(seq=6), message(seq=5)]})
    assert r.status_code == 422
    (detail,) = r.json()["detail"]
    assert detail["loc"] == ["body", "messages", 2, "seq"] and "messages[0]" in detail["msg"]
    assert dbsize(live_api) == 0


@pytest.mark.parametrize("path", ["/v1/shares", "/v1/shares:batch"])
def test_a_body_not_declared_json_is_415(live_api: LiveApi, path: str) -> None:
    body = orjson.dumps(message() if path == "/v1/shares" else {"messages": [message()]})
    with live_api.client() as c:
        for declared in ("text/plain", "application/x-www-form-urlencoded", None):
            headers = {} if declared is None else {"content-type": declared}
            r = c.post(path, content=body, headers=headers)
            assert r.status_code == 415 and "application/json" in r.json()["detail"], (headers, r.text)
        ok = c.post(path, content=body, headers={"content-type": "application/json; charset=utf-8"})
    assert ok.status_code == 202, ok.text
    assert dbsize(live_api) > 0


@pytest.mark.parametrize("path", ["/v1/shares", "/v1/shares:batch"])
def test_bodies_the_parser_refuses_are_422_with_its_reason_after_the_token(live_api: LiveApi,
                                                                          path: str) -> None:
    deep = b"[" * 100_000
    long_number = b'{"cav_id": "c", "seq": ' + b"9" * 5000 + b"}"
    headers = {"content-type": "application/json"}
    with live_api.client() as c:
        for raw in (deep, long_number):
            r = c.post(path, content=raw, headers=headers)
            assert r.status_code == 422, r.text
            assert r.json()["detail"][0]["msg"], r.text
    with live_api.client(token=None) as c:
        assert c.post(path, content=b"{not json", headers=headers).status_code == 401
    assert dbsize(live_api) == 0


def test_past_samples_are_stored_on_their_steps(live_api: LiveApi) -> None:
    now = round(time.time(), 1)
    past = [
        {
            "t": now - 0.1 * k,
            "own": {"lat": 41.8077, "lon": -72.2540 - 1e-5 * k},
            "sensed": [{"object_id": "o5", "lat": 41.8079, "lon": -72.2538 - 1e-5 * k}],
        }
        for k in range(1, 31)
    ]
    with live_api.client() as c:
        r = c.post("/v1/shares", json=message(t=now, past=past))
    assert r.status_code == 202 and r.json()["observations"] == 62
    client = redis.Redis.from_url(live_api.settings.redis_url)
    assert len(client.keys("hv:*:obs:*")) == 31


@pytest.mark.parametrize(
    ("body", "where"),
    [
        (message(own={"lat": 91.0, "lon": 0.0}), ["body", "own", "lat"]),
        (message(own={"lat": 0.0, "lon": -180.5}), ["body", "own", "lon"]),
        (message(own={"lat": 88.0, "lon": 0.0}), ["body", "own", "lat"]),  # beyond the covered latitudes
        (message(sensed=[{"object_id": "o1", "lat": -87.9, "lon": 0.0}]), ["body", "sensed", 0, "lat"]),
        (message(sensed=[{"object_id": "o1", "lat": 41.8, "lon": 200.0}]), ["body", "sensed", 0, "lon"]),
        (message(t=time.time() + 3600), ["body", "t"]),
        (message(t=time.time() - 3600), ["body", "t"]),
        (
            message(sensed=[{"object_id": f"o{i}", "lat": 41.8, "lon": -72.2} for i in range(65)]),
            ["body", "sensed"],
        ),
        (message(sensed=[{"object_id": "o1", "lat": 41.8, "lon": -72.2}] * 2),
         ["body", "sensed", 1, "object_id"]),
        # the sharing CAV itself as a sensed object (fusion would take it for an HV's position)
        (message(sensed=[{"object_id": "cav-17", "lat": 41.8, "lon": -72.2}]),
         ["body", "sensed", 0, "object_id"]),
        # strict types: lax mode stored `true` as latitude 1.0 and "12" as seq 12
        (message(own={"lat": True, "lon": -72.25}), ["body", "own", "lat"]),
        (message(own={"lat": "41.8077", "lon": -72.25}), ["body", "own", "lat"]),
        (message(seq="12"), ["body", "seq"]),
        (message(seq=True), ["body", "seq"]),
        (message(seq=-1), ["body", "seq"]),
        (message(cav_id="has space"), ["body", "cav_id"]),
        # a comma: the separator of the alarm filter's ids (such a target could never be subscribed to)
        (message(sensed=[{"object_id": "a,b", "lat": 41.8079, "lon": -72.2538}]),
         ["body", "sensed", 0, "object_id"]),
        (
            message(sensed=[{"object_id": "o1", "lat": 41.8, "lon": -72.2, "sd_m": -1}]),
            ["body", "sensed", 0, "sd_m"],
        ),
        (message(extra_field=1), ["body", "extra_field"]),
        (message(past=[{"t": time.time() + 1.0, "own": PAST_OWN}]), ["body", "past", 0, "t"]),
        (message(t=int(time.time()) + 0.26, past=[{"t": int(time.time()) + 0.25, "own": PAST_OWN}]),
         ["body", "past", 0, "t"]),  # both on one step (half up): the past sample would overwrite t's
        (message(t=time.time(), past=[{"t": time.time() - 10.5, "own": PAST_OWN}]),
         ["body", "past", 0, "t"]),  # older than PAST_MAX_AGE_S = 10 s before t
        (message(past=[{"t": time.time() - 1.0, "own": PAST_OWN,
                        "sensed": [{"object_id": "o1", "lat": 41.8, "lon": -72.2}] * 2}]),
         ["body", "past", 0, "sensed", 1, "object_id"]),
        (message(past=[{"t": time.time() - 1.0, "own": PAST_OWN,
                        "sensed": [{"object_id": "cav-17", "lat": 41.8, "lon": -72.2}]}]),
         ["body", "past", 0, "sensed", 0, "object_id"]),
        (message(own={"lat": 41.8077, "lon": -72.2540, "heading_deg": 360.0}),
         ["body", "own", "heading_deg"]),  # compass heading in [0, 360)
        # beyond HVWATCH_MAX_SENSE_RANGE_M (300 m): no sensor sees it, and each costs a tile step
        (message(sensed=[{"object_id": "o1", "lat": 41.8177, "lon": -72.2540}]), ["body", "sensed", 0]),
    ],
)
def test_invalid_messages_are_422_with_reason_and_store_nothing(
    live_api: LiveApi, body: dict, where: list
) -> None:
    with live_api.client() as c:
        r = c.post("/v1/shares", json=body)
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    assert any(d["loc"] == where for d in detail), detail
    assert all(d["msg"] for d in detail)
    assert dbsize(live_api) == 0


@pytest.mark.parametrize("literal", [b"NaN", b"Infinity", b"-Infinity"])
def test_non_finite_numbers_are_422(live_api: LiveApi, literal: bytes) -> None:
    raw = b'{"cav_id": "cav-1", "seq": 1, "t": %.1f, "own": {"lat": %s, "lon": -72.25}, "sensed": []}' % (
        time.time(),
        literal,
    )
    with live_api.client() as c:
        r = c.post("/v1/shares", content=raw, headers={"content-type": "application/json"})
    assert r.status_code == 422
    assert r.json()["detail"][0]["loc"] == ["body", "own", "lat"]
    assert "finite" in r.json()["detail"][0]["msg"]
    assert dbsize(live_api) == 0


def test_a_bad_message_rejects_the_whole_batch(live_api: LiveApi) -> None:
    good = [message(seq=i) for i in range(5)]
    bad = message(seq=9, own={"lat": 100.0, "lon": 0.0})
    with live_api.client() as c:
        r = c.post("/v1/shares:batch", json={"messages": [*good, bad]})
    assert r.status_code == 422
    assert r.json()["detail"][0]["loc"] == ["body", "messages", 5, "own", "lat"]
    assert dbsize(live_api) == 0


def test_a_body_of_many_bad_objects_gets_a_short_422(live_api: LiveApi) -> None:
    """Validation stops at the first bad list element (90 KB of 30 messages of 1,024 empty objects
    was 92,160 reasons, an 8.4 MB reply built while the event loop waited), and a reply lists at
    most MAX_REASONS reasons and says how many more there were (300 unknown keys of one object)."""
    from api.app import MAX_REASONS

    item = message(seq=1) | {"sensed": [{}] * 1024}
    with live_api.client() as c:
        many_objects = c.post("/v1/shares:batch", json={"messages": [item] * 30})
        many_keys = c.post("/v1/shares", json=message(seq=2) | {f"k{i}": 1 for i in range(300)})
    assert many_objects.status_code == 422
    assert len(many_objects.json()["detail"]) <= 4  # the first object's reasons
    assert many_objects.json()["detail"][0]["loc"][:4] == ["body", "messages", 0, "sensed"]
    detail = many_keys.json()["detail"]
    assert many_keys.status_code == 422 and len(detail) == MAX_REASONS + 1
    assert detail[-1]["type"] == "too_many_errors" and f"{300 - MAX_REASONS} more" in detail[-1]["msg"]
    assert dbsize(live_api) == 0


def test_a_request_over_too_many_region_steps_is_422_and_stores_nothing(redis_url: str) -> None:
    """Each message's own fix in a tile of its own, with 9 past samples: 8 messages are 80 (region,
    step) pairs of worker work, over a limit of 50 (a 386 kB batch was 6,400 region steps, 8 s of a
    worker's time); 4 of them (40) pass."""
    settings = service_settings(redis_url, max_region_steps_per_request=50)
    server, thread, url = start_api(settings)
    now = round(time.time(), 1)

    def spread(i: int) -> dict:
        own = {"lat": 41.8077 + 0.1 * i, "lon": -72.2540}  # 0.1 degrees apart: two tiles apart
        past = [{"t": now - 0.1 * k, "own": own} for k in range(1, 10)]
        return message(seq=i, t=now, own=own, sensed=[], past=past) | {"cav_id": f"cav-{i}"}

    try:
        headers = {"Authorization": f"Bearer {CAV_TOKEN}"}
        over = httpx.post(f"{url}/v1/shares:batch", json={"messages": [spread(i) for i in range(8)]},
                          headers=headers)
        assert over.status_code == 422, over.text
        (reason,) = over.json()["detail"]
        assert reason["input"] == 80 and "HVWATCH_MAX_REGION_STEPS_PER_REQUEST" in reason["msg"]
        assert redis.Redis.from_url(redis_url).dbsize() == 0
        within = httpx.post(f"{url}/v1/shares:batch", json={"messages": [spread(i) for i in range(4)]},
                            headers=headers)
        assert within.status_code == 202 and within.json()["accepted"] == 4
    finally:
        server.should_exit = True
        thread.join(timeout=10)


def test_batch_over_the_message_limit_is_422(redis_url: str) -> None:
    settings = service_settings(redis_url, max_batch_messages=3)
    server, thread, url = start_api(settings)
    try:
        r = httpx.post(
            f"{url}/v1/shares:batch",
            json={"messages": [message(seq=i) for i in range(4)]},
            headers={"Authorization": f"Bearer {CAV_TOKEN}"},
        )
        assert r.status_code == 422 and "at most 3" in r.json()["detail"][0]["msg"]
    finally:
        server.should_exit = True
        thread.join(timeout=10)


def test_body_over_the_limit_is_413_before_parsing(live_api: LiveApi) -> None:
    limit = live_api.settings.max_body_bytes
    with live_api.client() as c:
        declared = c.post(
            "/v1/shares", content=b"{" + b" " * limit + b"}", headers={"content-type": "application/json"}
        )

        def chunks():  # no Content-Length: the limit is enforced on the streamed bytes
            for _ in range(limit // 65536 + 2):
                yield b" " * 65536

        streamed = c.post("/v1/shares:batch", content=chunks(), headers={"content-type": "application/json"})
    for r in (declared, streamed):  # JSON like every other error, with the limit
        assert r.status_code == 413 and f"limit of {limit} bytes" in r.json()["detail"], r.text
    assert declared.headers["connection"] == "close"  # the declared body is not read: not sent either
    assert dbsize(live_api) == 0


def test_bearer_tokens(live_api: LiveApi) -> None:
    with live_api.client(token=None) as c:
        missing = c.post("/v1/shares", json=message())
    with live_api.client(token="nonsense") as c:
        wrong = c.post("/v1/shares", json=message())
    with live_api.client(token=SUB_TOKEN) as c:
        subscriber = c.post("/v1/shares:batch", json={"messages": [message()]})
    assert missing.status_code == 401 and missing.headers["www-authenticate"] == "Bearer"
    assert wrong.status_code == 403
    assert subscriber.status_code == 403
    assert dbsize(live_api) == 0


BOUND_TOKEN = "bound-cav-token"  # may post as cav-1 or any fleet-a/... only


@pytest.fixture()
def bound_api(redis_url: str) -> Iterator[LiveApi]:
    """An API with a bare token (any cav_id) and one bound to `cav-1|fleet-a/*`."""
    settings = service_settings(redis_url, cav_tokens=(CAV_TOKEN, f"{BOUND_TOKEN}@cav-1|fleet-a/*"))
    server, thread, url = start_api(settings)
    yield LiveApi(url, settings)
    server.should_exit = True
    thread.join(timeout=10)


def test_a_bound_token_posts_as_its_own_cav_ids(bound_api: LiveApi) -> None:
    with bound_api.client(token=BOUND_TOKEN) as c:
        exact = c.post("/v1/shares", json=message(cav_id="cav-1"))
        prefixed = c.post("/v1/shares:batch", json={"messages": [message(cav_id="fleet-a/7", seq=s)
                                                                 for s in (1, 2)]})
    assert exact.status_code == 202 and exact.json()["status"] == "accepted", exact.text
    assert prefixed.status_code == 202 and prefixed.json()["accepted"] == 2, prefixed.text
    assert exact.json()["observations"] + prefixed.json()["observations"] == 6
    client = redis.Redis.from_url(bound_api.settings.redis_url)
    # one observation list element per request and region step: both requests are stored
    assert sum(client.llen(k) for k in client.keys("hv:*:obs:*")) >= 2
    assert sum(client.xlen(keys.due_stream(p)) for p in range(bound_api.settings.partitions)) >= 1


def test_a_bound_token_posting_as_another_cav_id_is_403_and_stores_nothing(bound_api: LiveApi) -> None:
    foreign = message(cav_id="cav-17", seq=5)
    with bound_api.client(token=BOUND_TOKEN) as c:
        single = c.post("/v1/shares", json=foreign)
        # a prefix is no substring match: "fleet-a" itself and "fleet-ab/1" are not under fleet-a/
        near = [c.post("/v1/shares", json=message(cav_id=cav)) for cav in ("fleet-a", "fleet-ab/1", "cav-10")]
    assert single.status_code == 403, single.text
    assert "'cav-17'" in single.json()["detail"] and BOUND_TOKEN not in single.text
    assert [r.status_code for r in near] == [403, 403, 403]
    assert dbsize(bound_api) == 0
    with bound_api.client() as c:  # the real cav-17's (bare token) seq 5 was not pre-claimed
        real = c.post("/v1/shares", json=foreign)
    assert real.status_code == 202 and real.json()["status"] == "accepted", real.text


def test_one_foreign_cav_id_refuses_the_whole_batch(bound_api: LiveApi) -> None:
    messages = [message(cav_id="cav-1", seq=1), message(cav_id="fleet-a/2", seq=1),
                message(cav_id="cav-9", seq=1), message(cav_id="cav-8", seq=1)]
    with bound_api.client(token=BOUND_TOKEN) as c:
        r = c.post("/v1/shares:batch", json={"messages": messages})
        # the bound check comes before the limits: a foreign and invalid batch is still a 403
        late = c.post("/v1/shares:batch", json={"messages": [message(cav_id="cav-9", t=time.time() - 3600)]})
    assert r.status_code == 403, r.text
    detail = r.json()["detail"]
    assert "messages[2] and 1 more" in detail and "'cav-9'" in detail and "nothing of the batch" in detail
    assert BOUND_TOKEN not in r.text
    assert late.status_code == 403, late.text
    assert dbsize(bound_api) == 0
    with bound_api.client(token=BOUND_TOKEN) as c:  # the CAV's own messages alone go through
        ok = c.post("/v1/shares:batch", json={"messages": messages[:2]})
    assert ok.status_code == 202 and ok.json()["accepted"] == 2, ok.text


def test_a_bare_token_beside_bound_ones_still_posts_as_any_cav_id(bound_api: LiveApi) -> None:
    with bound_api.client() as c:
        r = c.post("/v1/shares:batch", json={"messages": [message(cav_id=f"cav-{i}") for i in range(3)]})
    assert r.status_code == 202 and r.json()["accepted"] == 3, r.text


@pytest.fixture()
def limited_api(redis_url: str) -> Iterator[LiveApi]:
    """An API letting each cav_id post 2 messages at once and 1 per second after."""
    settings = service_settings(redis_url, cav_max_messages_per_s=1.0, cav_burst_messages=2)
    server, thread, url = start_api(settings)
    yield LiveApi(url, settings)
    server.should_exit = True
    thread.join(timeout=10)


def test_a_cav_over_the_rate_limit_is_429_with_retry_after_and_stores_nothing(limited_api: LiveApi) -> None:
    now = round(time.time(), 1)
    client = redis.Redis.from_url(limited_api.settings.redis_url)

    def stored() -> int:  # one element per request and region step
        return sum(client.llen(k) for k in client.keys("hv:*:obs:*"))

    with limited_api.client() as c:
        first = [c.post("/v1/shares", json=message(seq=s, t=now)) for s in (1, 2)]
        before = stored()
        over = c.post("/v1/shares", json=message(seq=3, t=now))
        after = stored()
        other = c.post("/v1/shares", json=message(seq=1, t=now, cav_id="cav-18"))  # its own bucket
        metrics = c.get("/metrics").text
    assert [r.status_code for r in first] == [202, 202] and other.status_code == 202
    assert over.status_code == 429, over.text
    assert over.headers["retry-after"] == "1"
    assert over.json()["detail"] == ("cav_id 'cav-17' is over 1 messages per second (burst 2); "
                                     "nothing was stored")
    assert after == before == 2 and stored() == 3
    assert 'hvwatch_ingest_messages_total{status="rate_limited"} 1.0' in metrics
    assert 'hvwatch_ingest_requests_total{code="429",endpoint="shares"} 1.0' in metrics


def test_a_batch_refuses_only_the_messages_over_the_rate_limit(limited_api: LiveApi) -> None:
    now = round(time.time(), 1)
    batch = {"messages": [*(message(seq=s, t=now) for s in (1, 2, 3)), message(seq=1, t=now, cav_id="cav-9")]}
    with limited_api.client() as c:
        reply = c.post("/v1/shares:batch", json=batch)
        again = c.post("/v1/shares:batch", json={"messages": [message(seq=3, t=now)]})
    assert reply.status_code == 202, reply.text
    body = reply.json()
    assert [r["status"] for r in body["results"]] == ["accepted", "accepted", "rate_limited", "accepted"]
    assert body["results"][2] == {"cav_id": "cav-17", "seq": 3, "status": "rate_limited", "observations": 0,
                                  "late_samples": 0}
    assert (body["accepted"], body["rate_limited"], body["duplicates"]) == (3, 1, 0)
    assert reply.headers["retry-after"] == "1"
    # the refused message was not stored, so sent again once a token is back it is accepted, not a duplicate
    assert again.json()["results"][0]["status"] == "rate_limited"
    time.sleep(1.05)
    with limited_api.client() as c:
        later = c.post("/v1/shares:batch", json={"messages": [message(seq=3, t=now)]})
    assert later.json()["results"][0]["status"] == "accepted" and "retry-after" not in later.headers


def test_a_resent_batch_gets_its_refused_messages_stored(limited_api: LiveApi) -> None:
    """A batch over the limit, sent again whole as ShareBatch says (once a token is back): the
    messages applied the first time are duplicates that take no token, so the refused one is
    accepted (before: the duplicates took the tokens, and it was refused again, every time). A
    retry of an accepted single message is a duplicate, not a 429, however empty the bucket."""
    now = round(time.time(), 1)
    batch = {"messages": [message(seq=s, t=now) for s in (1, 2, 3)]}
    with limited_api.client() as c:
        first = c.post("/v1/shares:batch", json=batch)
        single = c.post("/v1/shares", json=message(seq=1, t=now))  # the bucket is empty now
    assert [r["status"] for r in first.json()["results"]] == ["accepted", "accepted", "rate_limited"]
    assert single.status_code == 202 and single.json()["status"] == "duplicate", single.text
    time.sleep(float(first.headers["retry-after"]) + 0.05)
    with limited_api.client() as c:
        again = c.post("/v1/shares:batch", json=batch)
    statuses = [r["status"] for r in again.json()["results"]]
    assert statuses == ["duplicate", "duplicate", "accepted"], again.text

