"""Ingestion: settings limits, the mapping of messages onto region steps, and the Redis store."""

from __future__ import annotations

import asyncio
import time

import orjson
import pytest
import redis
import redis.asyncio as aioredis

from api.schemas import ShareMessage
from services import keys
from services.ingest import ShareStore, check_limits, decode_element, plan_messages, step_of
from services.settings import Settings

NOW = 1_765_600_000.0


def msg(
    seq: int = 1,
    t: float = NOW,
    lat: float = 41.8077,
    lon: float = -72.2540,
    sensed=None,
    past=None,
    cav: str = "cav-1",
) -> ShareMessage:
    body = {
        "cav_id": cav,
        "seq": seq,
        "t": t,
        "own": {"lat": lat, "lon": lon},
        "sensed": sensed if sensed is not None else [{"object_id": "o1", "lat": lat + 1e-4, "lon": lon}],
    }
    if past is not None:
        body["past"] = past
    return ShareMessage(**body)


def test_step_grid_rounds_half_up() -> None:
    assert step_of(1765600000.3) == 17656000003
    assert step_of(1765600000.25) == 17656000003
    assert step_of(1765600000.2499) == 17656000002


def test_limits() -> None:
    s = Settings(max_clock_skew_s=5, max_objects=2, max_past_samples=1)
    ok = msg(t=NOW)
    assert check_limits([ok], s, NOW + 4.9) == []
    (skew,) = check_limits([ok], s, NOW + 6)
    assert skew["loc"] == ("body", "t") and "-6.000 s" in skew["msg"]
    many = msg(sensed=[{"object_id": f"o{i}", "lat": 41.8078, "lon": -72.2540} for i in range(3)])
    (too_many,) = check_limits([many], s, NOW)
    assert too_many["loc"] == ("body", "sensed")
    past = [{"t": NOW - 0.1 * k, "own": {"lat": 41.8, "lon": -72.2}} for k in (1, 2)]
    (too_old,) = check_limits([msg(past=past)], s, NOW, loc_prefix=("body", "messages"), indexed=True)
    assert too_old["loc"] == ("body", "messages", 0, "past")
    assert check_limits([ok], Settings(max_clock_skew_s=0), NOW + 1e6) == []  # 0 disables the skew check


def test_a_message_dated_ahead_of_the_server_clock_has_its_own_tighter_limit() -> None:
    """Late by up to the skew is accepted (queues, retries), ahead by more than `max_clock_ahead_s`
    is not: a fast clock dates reports into steps that have not happened. Skew 0 turns both off."""
    s = Settings(max_clock_skew_s=30, max_clock_ahead_s=1.0)
    assert check_limits([msg(t=NOW + 0.9)], s, NOW) == []
    assert check_limits([msg(t=NOW - 29.0)], s, NOW) == []
    (ahead,) = check_limits([msg(t=NOW + 1.5)], s, NOW)
    assert ahead["loc"] == ("body", "t") and "+1.500 s ahead" in ahead["msg"]
    assert "HVWATCH_MAX_CLOCK_AHEAD_S" in ahead["msg"]
    (late,) = check_limits([msg(t=NOW - 31.0)], s, NOW)
    assert "-31.000 s" in late["msg"] and "HVWATCH_MAX_CLOCK_SKEW_S" in late["msg"]
    any_t = Settings(max_clock_skew_s=30, t_grid_tolerance_s=0.05)
    (just_late,) = check_limits([msg(t=NOW - 30.04)], any_t, NOW)  # never "-30.0 s (limit -30 s)"
    assert "-30.040 s" in just_late["msg"]
    tight_skew = Settings(max_clock_skew_s=1.5, max_clock_ahead_s=5.0)
    (capped,) = check_limits([msg(t=NOW + 2.0)], tight_skew, NOW)  # the lower of the two limits, named
    assert "limit +1.5 s, HVWATCH_MAX_CLOCK_SKEW_S" in capped["msg"]
    assert check_limits([msg(t=NOW + 100.0)], Settings(max_clock_skew_s=0, max_clock_ahead_s=1.0), NOW) == []


def test_a_sample_off_the_10_hz_grid_is_refused_with_its_offset() -> None:
    """Put on the nearest step, samples 0.1 s apart half a step off the grid (a sensor at another
    phase, with jitter) fell on one step and left the next empty: dated up to 50 ms wrong."""
    s = Settings(max_clock_skew_s=30)
    grid = round(NOW, 1)
    assert check_limits([msg(t=grid + 0.019)], s, grid) == []
    (off,) = check_limits([msg(t=grid + 0.048)], s, grid)
    assert off["loc"] == ("body", "t") and "+48.000 ms off the 10 Hz grid" in off["msg"]
    # exactly the limit passes whatever the float rounding of t (x.08 was refused, x.12 not)
    for frac in (0.02, 0.08, 0.12, 0.88, 0.92, 0.98):
        assert check_limits([msg(t=round(NOW) + 7 + frac)], s, round(NOW) + 7) == [], frac
    (just_past,) = check_limits([msg(t=grid + 0.020001)], s, grid)
    assert "+20.001 ms" in just_past["msg"]
    assert "HVWATCH_T_GRID_TOLERANCE_S" in off["msg"]
    past = [{"t": grid - 0.1 - 0.03, "own": {"lat": 41.8, "lon": -72.2}}]
    (late,) = check_limits([msg(t=grid, past=past)], s, grid)
    assert late["loc"] == ("body", "past", 0, "t") and "-30.000 ms" in late["msg"]
    assert check_limits([msg(t=grid + 0.048)], Settings(t_grid_tolerance_s=0.05), grid) == []  # off


def test_sensed_objects_beyond_the_sense_range_are_refused() -> None:
    """An object far from the CAV (one region tile step each, for ~45 bytes of body) is a 422; the
    range is measured across the antimeridian and in past samples too."""
    s = Settings(max_sense_range_m=300)
    near = msg(sensed=[{"object_id": "o1", "lat": 41.8077 + 250 / 111_320, "lon": -72.2540}])
    assert check_limits([near], s, NOW) == []
    far = msg(sensed=[{"object_id": "o1", "lat": 41.8077, "lon": -72.2540},
                      {"object_id": "o2", "lat": -33.87, "lon": 151.21}])  # Sydney, from Connecticut
    (reason,) = check_limits([far], s, NOW)
    assert reason["loc"] == ("body", "sensed", 1) and "300 m" in reason["msg"]
    across = msg(lon=179.9999, sensed=[{"object_id": "o1", "lat": 41.8077, "lon": -179.9999}])  # 17 m
    assert check_limits([across], s, NOW) == []
    past = [{"t": NOW - 0.1, "own": {"lat": 41.8, "lon": -72.2},
             "sensed": [{"object_id": "o9", "lat": 41.81, "lon": -72.2}]}]  # 1.1 km north
    (reason,) = check_limits([msg(past=past)], s, NOW, loc_prefix=("body", "messages"), indexed=True)
    assert reason["loc"] == ("body", "messages", 0, "past", 0, "sensed", 0)


def test_positions_beyond_the_covered_latitudes_are_refused() -> None:
    """Poleward of `keys.covered_lat_deg` a tile is narrower than the worker's halo: refused by name."""
    assert round(keys.covered_lat_deg(0.05), 1) == 87.4 and round(keys.covered_lat_deg(0.01), 1) == 77.0
    s = Settings(max_clock_skew_s=0)
    polar = msg(lat=87.5, lon=10.0, sensed=[{"object_id": "o1", "lat": 87.501, "lon": 10.0}],
                past=[{"t": NOW - 0.1, "own": {"lat": 89.0, "lon": 10.0}}])
    reasons = check_limits([polar], s, NOW)
    assert [r["loc"] for r in reasons] == [
        ("body", "own", "lat"), ("body", "sensed", 0, "lat"), ("body", "past", 0, "own", "lat"),
    ]
    assert "87.4" in reasons[0]["msg"] and reasons[1]["input"] == 87.501
    assert check_limits([msg(lat=87.3, lon=10.0)], s, NOW) == []
    # smaller tiles cover less
    small_tiles = Settings(max_clock_skew_s=0, region_deg=0.01)
    (narrow,) = check_limits([msg(lat=78.2, lon=15.6, sensed=[])], small_tiles, NOW)
    assert narrow["loc"] == ("body", "own", "lat") and "77.0" in narrow["msg"]


def test_plan_splits_by_region_and_flags_past_samples() -> None:
    s = Settings(partitions=64, region_deg=0.05)
    # the CAV sits in one tile, one object across the tile border in the next one east
    border_lon = -72.25
    m = msg(
        lon=border_lon - 1e-4,
        sensed=[
            {"object_id": "east", "lat": 41.8077, "lon": border_lon + 1e-4},
            {"object_id": "west", "lat": 41.8077, "lon": border_lon - 2e-4},
        ],
        past=[{"t": NOW - 0.1, "own": {"lat": 41.8077, "lon": border_lon - 2e-4}}],
    )
    plans = plan_messages([m], s)
    regions = {}
    for partition, plan in plans.items():
        for (region, step), slot in plan.slots.items():
            regions[(region, step)] = (partition, plan.past[slot])
            assert partition == keys.partition_of(region, 64)
    west, east = (
        keys.region_of(41.8077, border_lon - 1e-4, 0.05),
        keys.region_of(41.8077, border_lon + 1e-4, 0.05),
    )
    assert west != east
    step = step_of(NOW)
    assert regions[(west, step)][1] is False and regions[(east, step)][1] is False
    assert regions[(west, step - 1)][1] is True  # the past sample
    chunks = [orjson.loads(c) for plan in plans.values() for per_msg in plan.chunks for _slot, c in per_msg]
    vids = sorted(v for c in chunks for v in c[1])
    assert vids == ["cav-1", "cav-1", "east", "west"]
    own_rows = [(c[1][i], c[4][i]) for c in chunks for i in range(len(c[1]))]
    assert ("cav-1", 1) in own_rows and ("east", 0) in own_rows


def test_store_applies_once_per_partition_and_reports_duplicates(redis_url: str) -> None:
    s = Settings(redis_url=redis_url, partitions=8, region_deg=0.05)
    border_lon = -72.25
    m = msg(
        seq=7, lon=border_lon - 1e-4, sensed=[{"object_id": "east", "lat": 41.8077, "lon": border_lon + 1e-4}]
    )

    async def go():
        client = aioredis.Redis.from_url(redis_url)
        store = ShareStore(client, s)
        first = await store.apply([m, msg(seq=8, cav="cav-2")])
        again = await store.apply([m])
        await client.aclose()
        return first, again

    first, again = asyncio.run(go())
    assert [a["status"] for a in first] == ["accepted", "accepted"] and first[0]["observations"] == 2
    assert again[0]["status"] == "duplicate" and again[0]["observations"] == 0
    r = redis.Redis.from_url(redis_url)
    obs_keys = sorted(k.decode() for k in r.keys("hv:*:obs:*"))
    assert len(obs_keys) == 2  # one per region
    elements = [decode_element(e) for k in obs_keys for e in r.lrange(k, 0, -1)]
    assert sum(len(e) for e in elements) == 3  # m's two chunks (one per region) and cav-2's
    due = [f for p in range(8) for _id, f in r.xrange(keys.due_stream(p))]
    assert len(due) == 2 and all(int(f[b"s"]) == step_of(NOW) for f in due)
    assert all(0 < r.pttl(k) <= s.obs_ttl_s * 1000 for k in obs_keys)


def test_the_ack_says_which_samples_came_after_their_step_was_detected(redis_url: str) -> None:
    """A CAV's backlog after being offline is stored (history) but its steps are not detected again;
    the ack said nothing of it, and nothing counted it (a swerve in such a backlog is never alarmed)."""
    s = Settings(redis_url=redis_url, partitions=1, max_clock_skew_s=0)
    region = keys.region_of(41.8077, -72.2540, s.region_deg)
    r = redis.Redis.from_url(redis_url)

    async def apply(m: ShareMessage) -> dict:
        client = aioredis.Redis.from_url(redis_url)
        (ack,) = await ShareStore(client, s).apply([m])
        await client.aclose()
        return ack

    assert asyncio.run(apply(msg(seq=1, cav="cav-1")))["late_samples"] == 0
    r.zadd(keys.region_index(0), {region: step_of(NOW)})  # a worker committed the region at NOW's step
    assert asyncio.run(apply(msg(seq=1, cav="cav-2")))["late_samples"] == 1
    assert asyncio.run(apply(msg(seq=2, cav="cav-2", t=NOW + 0.1)))["late_samples"] == 0
    past = [{"t": NOW - 0.1 * k, "own": {"lat": 41.8077, "lon": -72.2540}} for k in (1, 2)]
    backlog = asyncio.run(apply(msg(seq=3, cav="cav-3", t=NOW + 0.2, past=past)))
    assert backlog["late_samples"] == 2 and backlog["status"] == "accepted"
    assert asyncio.run(apply(msg(seq=3, cav="cav-3", t=NOW + 0.2, past=past)))["late_samples"] == 0  # a retry


@pytest.mark.parametrize("host_off_s", [-5.0, 5.0])
def test_arrivals_are_stamped_on_redis_clock(redis_url: str, host_off_s: float) -> None:
    """The due entry's arrival time is what the workers' grace runs from, on Redis's clock: an API
    host clock 5 s off stamped it 5 s off (a step detected 5 s late, or at once without its grace)."""
    s = Settings(redis_url=redis_url, partitions=1, max_clock_skew_s=0)

    async def apply() -> None:
        client = aioredis.Redis.from_url(redis_url)
        store = ShareStore(client, s)
        store.clock.wall_s = lambda: time.time() + host_off_s
        await store.apply([msg(seq=1)])
        await client.aclose()

    asyncio.run(apply())
    r = redis.Redis.from_url(redis_url)
    ((entry_id, fields),) = r.xrange(keys.due_stream(0))
    assert abs(int(fields[b"ms"]) - int(entry_id.split(b"-")[0])) < 1000  # the XADD's id: Redis's ms


def test_a_later_write_does_not_keep_a_steps_raw_positions_alive(redis_url: str) -> None:
    """Privacy: a step's raw chunks expire obs_ttl_s after its FIRST chunk; a late or re-sent sample of
    the same step (any t within the clock-skew limit) must not restart the clock."""
    s = Settings(redis_url=redis_url, partitions=1)

    async def apply(m: ShareMessage) -> None:
        client = aioredis.Redis.from_url(redis_url)
        await ShareStore(client, s).apply([m])
        await client.aclose()

    asyncio.run(apply(msg(seq=1, cav="cav-1")))
    r = redis.Redis.from_url(redis_url)
    (obs_key,) = r.keys("hv:*:obs:*")
    r.pexpire(obs_key, 2000)  # as if 13 of its 15 s had passed
    asyncio.run(apply(msg(seq=1, cav="cav-2")))  # another CAV's report of the same step, later
    assert r.llen(obs_key) == 2 and 0 < r.pttl(obs_key) <= 2000


def test_the_due_stream_forgets_entries_older_than_the_state_ttl(redis_url: str) -> None:
    """Acknowledged due entries stay in a stream: the ingest script trims those older than
    state_ttl_s (by the server's clock), every one of them, so the stream is no long-lived log of
    where CAVs posted; and the stream expires state_ttl_s after its last entry, so a partition gone
    quiet does not keep its last entries (an SRE review found 37-minute-old ones at a 10-minute TTL)."""
    s = Settings(redis_url=redis_url, partitions=1, state_ttl_s=600)
    r = redis.Redis.from_url(redis_url)
    stream = keys.due_stream(0)
    old_ms = int(r.time()[0]) * 1000 - 7200 * 1000
    for i in range(250):  # two hours old, more than two of the stream's 100-entry nodes
        r.xadd(stream, {"r": "x", "s": i, "ms": old_ms}, id=f"{old_ms}-{i + 1}")

    async def apply() -> None:
        client = aioredis.Redis.from_url(redis_url)
        await ShareStore(client, s).apply([msg(seq=1)])
        await client.aclose()

    asyncio.run(apply())
    entries = r.xrange(stream)
    assert len(entries) == 1 and entries[0][1][b"r"] != b"x"  # only the new entry is left
    assert 0 < r.pttl(stream) <= 600_000


def test_replay_guards_share_a_small_hash_per_64_seqs(redis_url: str) -> None:
    """One guard key per message was 150 bytes of Redis memory for replay_ttl_s at 10 Hz per CAV;
    a hash per 64 consecutive seqs keeps every guard (duplicates and conflicts still told apart,
    whichever bucket) in a fraction of that, each bucket expiring replay_ttl_s after its newest seq."""
    s = Settings(redis_url=redis_url, partitions=4, region_deg=0.05)
    first_batch = [msg(seq=q, t=NOW + q / 10) for q in range(130)]
    partition = keys.partition_of(keys.region_of(41.8077, -72.2540, s.region_deg), s.partitions)
    # a guard of the former layout (a string per message), left by a service upgraded without a
    # flush, under the name the bucket of seqs 64-127 would have had with the old prefix
    redis.Redis.from_url(redis_url).set(f"hv:{keys.tag(partition)}:seen:cav-1:1", b"x", px=60_000)

    async def go():
        client = aioredis.Redis.from_url(redis_url)
        store = ShareStore(client, s)
        first = await store.apply(first_batch)
        again = await store.apply([msg(seq=5, t=NOW + 0.5), msg(seq=129, t=NOW + 12.9),
                                   msg(seq=70, t=NOW + 7.0, lat=41.8078)])
        await client.aclose()
        return first, again

    first, again = asyncio.run(go())
    assert all(a["status"] == "accepted" for a in first)
    assert [a["status"] for a in again] == ["duplicate", "duplicate", "conflict"]
    r = redis.Redis.from_url(redis_url)
    guards = sorted(k.decode() for k in r.keys("hv:*:guards:*"))
    assert guards == sorted(keys.replay_guard(partition, "cav-1", q)[0] for q in (0, 64, 128))
    assert [r.hlen(k) for k in sorted(guards, key=lambda k: int(k.rsplit(":", 1)[1]))] == [64, 64, 2]
    assert all(0 < r.pttl(k) <= s.replay_ttl_s * 1000 for k in guards)
    full = keys.replay_guard(partition, "cav-1", 0)[0]
    assert r.memory_usage(full) / 64 < 40  # bytes per guard (21 measured; a key each: 150)
