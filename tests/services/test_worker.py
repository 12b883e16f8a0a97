"""The worker against a real Redis, checked against the offline computation of the same fleet."""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import redis
from service_fleet import build_fleet, committed_regions, messages_at, offline_reference

from api.schemas import ShareMessage
from services import keys, redis_client
from services.detectors import CuSum
from services.ingest import ShareStore
from services.regions import WARM_STEPS, PredBlob, RegionState
from services.settings import Settings
from services.worker import COMMIT_LUA, Item, Worker, load_models

T0_S = 1_765_600_000.0
STEP0 = round(T0_S * 10)


@pytest.fixture()
def artifacts(tmp_path: Path) -> Path:
    # a calibration for the constant-velocity predictor on exact positions (test data, not shipped)
    doc = {
        "schema": "hvwatch.detector/1",
        "noise_levels": {"0": {"cusum": {"mu0": 0.05, "sigma0": 0.05, "mu1": 1.0, "sigma1": 0.5}}},
    }
    (tmp_path / "highway-cv.detector.json").write_text(json.dumps(doc))
    return tmp_path


def make_settings(redis_url: str, artifacts: Path, **extra) -> Settings:
    base = {
        "redis_url": redis_url,
        "predictor": "cv",
        "artifacts_dir": artifacts,
        "max_clock_skew_s": 0,
        "due_grace_ms": 0,
        "partitions": 4,
    }
    return Settings(**(base | extra))


def ingest(settings: Settings, fleet, steps: range | None = None) -> None:
    async def go() -> None:
        client = redis_client.async_client(settings)
        store = ShareStore(client, settings)
        for s in steps or range(fleet.x_m.shape[0]):
            await store.apply([ShareMessage(**m) for m in messages_at(fleet, s, T0_S)])
        await client.aclose()

    asyncio.run(go())


def drain(worker: Worker, settings: Settings, timeout_s: float = 30.0) -> None:
    """Run the worker until every due entry of every partition is acknowledged."""
    client = redis_client.sync_client(settings)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        worker.run_once()
        if due_backlog(client, range(settings.partitions)) == 0 and not worker.buffer:
            return
    raise AssertionError("the worker did not drain the due streams in time")


def drain_together(workers: list[Worker], settings: Settings, timeout_s: float = 60.0) -> None:
    """Run the workers in turn until every due entry is acknowledged and none has work waiting."""
    client = redis_client.sync_client(settings)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for w in workers:
            w.run_once()
        if all(not w.buffer and not w.pending for w in workers) and not due_backlog(
            client, range(settings.partitions)
        ):
            return
    raise AssertionError("the workers did not drain the due streams in time")


def assert_handed_over_exactly(workers: list[Worker], settings: Settings, detector, expected_alarms: set,
                               expected_counts: dict[str, int]) -> None:
    """Two workers, a tile each, found together exactly what one offline pass finds."""
    client = redis_client.sync_client(settings)
    used = committed_regions(client, settings.partitions)
    owners = {i for r in used for i, w in enumerate(workers)
              if keys.partition_of(r, settings.partitions) in w.owned}
    assert len(used) == 2 and owners == {0, 1}  # the crossing is handed over between the two workers
    assert service_alarms(settings) == expected_alarms
    counts = committed_counts(settings, detector)
    assert {k: v for k, v in counts.items() if v} == {k: v for k, v in expected_counts.items() if v}


def due_backlog(client, partitions: Iterable[int]) -> int:
    """Due entries not yet acknowledged (pending or not delivered yet) over these partitions."""
    busy = 0
    for p in partitions:
        stream = keys.due_stream(p)
        if not client.exists(stream):
            continue
        groups = client.xinfo_groups(stream)
        busy += sum(int(g["pending"]) + int(g.get("lag") or 0) for g in groups) if groups else 1
    return busy


def service_alarms(settings: Settings) -> set[tuple[str, int]]:
    client = redis_client.sync_client(settings)
    return {(f[b"target_id"].decode(), int(f[b"step"]) - STEP0) for _id, f in client.xrange(keys.ALARMS)}


def committed_counts(settings: Settings, detector) -> dict[str, int]:
    """n_updates per target from the committed region states (the freshest copy of each)."""
    client = redis_client.sync_client(settings)
    best: dict[str, tuple[int, int]] = {}
    for region in committed_regions(client, settings.partitions):
        step, blob = client.hmget(
            keys.region_state(keys.partition_of(region, settings.partitions), region), ["step", "blob"]
        )
        state, _ = RegionState.from_blob(int(step), blob, detector)
        for i, name in enumerate(state.ids):
            if name not in best or state.last_step[i] > best[name][0]:
                best[name] = (int(state.last_step[i]), int(state.det["n_updates"][i]))
    return {name: n for name, (_s, n) in best.items()}


@pytest.mark.parametrize("origin_lon", [-72.2540, 179.9960], ids=["connecticut", "antimeridian"])
def test_worker_matches_offline_reference(redis_url: str, artifacts: Path, origin_lon: float) -> None:
    settings = make_settings(redis_url, artifacts)
    # both origins put a tile border ~330 m east of the start: at -72.25, or at 180 where the lon
    # index wraps from 3599 to -3600 (the halo and the hand-over must stitch the two)
    fleet = build_fleet(steps=120, abnormal_at=70, origin=(origin_lon, 41.8077))
    assert (fleet.lon.max() > 179.9) == (fleet.lon.min() < -179.9)  # the antimeridian one crosses
    predictor, detector = load_models(settings)
    expected_alarms, expected_counts = offline_reference(fleet, predictor, detector)
    assert ("hv-0", 71) in expected_alarms  # the swerve is caught within a step by the reference
    ingest(settings, fleet)
    worker = Worker(settings, "w-test", models=(predictor, detector))
    drain(worker, settings)
    assert service_alarms(settings) == expected_alarms
    counts = committed_counts(settings, detector)
    assert {k: v for k, v in counts.items() if v} == {k: v for k, v in expected_counts.items() if v}
    # the fleet drives across a region border: more than one region was used
    assert len(committed_regions(redis.Redis.from_url(redis_url), settings.partitions)) >= 2


def test_a_target_crossing_a_latitude_border_is_scored_in_the_frame_of_its_prediction(
    redis_url: str, artifacts: Path
) -> None:
    # North of 80 degrees two tiles' east scales differ by 0.5 %: a prediction made south of the
    # border (in that tile's metres) scored in the northern tile's frame is 3.5 cm off at 50 m/s,
    # which this tight calibration (normal errors ~1e-6 m on a straight road) alarms on.
    doc = {"schema": "hvwatch.detector/1", "noise_levels": {"0": {"cusum": {
        "mu0": 0.001, "sigma0": 0.001, "mu1": 0.03, "sigma1": 0.01}}}}
    (artifacts / "highway-cv.detector.json").write_text(json.dumps(doc))
    settings = make_settings(redis_url, artifacts)
    fleet = build_fleet(steps=120, speed_mps=50.0, abnormal_at=None, origin=(15.6, 79.997), heading_deg=45.0)
    assert fleet.lat[40].max() < 80.0 < fleet.lat[-1].min()  # every vehicle crosses after its warm-up
    predictor, detector = load_models(settings)
    expected_alarms, expected_counts = offline_reference(fleet, predictor, detector)
    assert not expected_alarms
    ingest(settings, fleet)
    worker = Worker(settings, "w-test", models=(predictor, detector))
    drain(worker, settings)
    assert service_alarms(settings) == set()
    counts = committed_counts(settings, detector)
    assert {k: v for k, v in counts.items() if v} == {k: v for k, v in expected_counts.items() if v}


@pytest.mark.parametrize(("jump_steps", "dlat", "dlon"), [
    (1, 0.01, 0.0), (20, 0.01, 0.0),  # 1.1 km north
    (1, 6 / 111_320, 0.0), (20, 6 / 111_320, 0.0),  # 6 m to the side: at 25 m/s no speed test sees it
    (20, 0.0, -10 / 83_000),  # 10 m back: less than the car's own 2.5 m per sample ahead, net
], ids=["1km-one-sample", "1km-two-seconds", "6m-one-sample", "6m-two-seconds", "10m-back-two-seconds"])
def test_a_gps_jump_in_the_reports_raises_no_alarm(redis_url: str, artifacts: Path, jump_steps: int,
                                                   dlat: float, dlon: float) -> None:
    # every CAV's report of hv-3 jumps (a glitch, e.g. the observers' GNSS) for jump_steps steps
    # from step 80: no vehicle moves so, so none of it is scored or predicted from
    settings = make_settings(redis_url, artifacts)
    fleet = build_fleet(steps=120, abnormal_at=None)
    predictor, detector = load_models(settings)
    expected_alarms, expected_counts = offline_reference(fleet, predictor, detector)
    assert not expected_alarms

    async def go() -> None:
        client = redis_client.async_client(settings)
        store = ShareStore(client, settings)
        for s in range(fleet.x_m.shape[0]):
            msgs = messages_at(fleet, s, T0_S)
            if 80 <= s < 80 + jump_steps:
                for m in msgs:
                    for o in m["sensed"]:
                        if o["object_id"] == "hv-3":
                            o["lat"] += dlat
                            o["lon"] += dlon
            await store.apply([ShareMessage(**m) for m in msgs])
        await client.aclose()

    asyncio.run(go())
    worker = Worker(settings, "w-test", models=(predictor, detector))
    drain(worker, settings)
    assert service_alarms(settings) == set()
    counts = committed_counts(settings, detector)
    assert {k: v for k, v in counts.items() if k != "hv-3"} == {k: v for k, v in expected_counts.items()
                                                                 if k != "hv-3" and v}
    # hv-3 is scored until the jump and again once a prediction from clean samples meets clean ones
    assert 0 < counts["hv-3"] < expected_counts["hv-3"]
    client = redis_client.sync_client(settings)
    assert float(client.hget(keys.STATS, "errors_implausible")) >= 1


@pytest.mark.parametrize("gate_m", [5.0, 0.0], ids=["gated", "ungated"])
def test_a_cav_whose_clock_is_slow_is_outvoted_not_averaged(redis_url: str, artifacts: Path,
                                                            gate_m: float) -> None:
    # cav-1's clock runs 0.3 s slow: each of its reports lands 3 steps early, where the others saw
    # the vehicle 7.5 m behind, and arrives after that step was scored (as live): averaged in, it
    # bends every history the model reads; past HVWATCH_FUSION_GATE_M it is outvoted or dropped
    settings = make_settings(redis_url, artifacts, fusion_gate_m=gate_m)
    fleet = build_fleet(steps=120, abnormal_at=None)
    predictor, detector = load_models(settings)
    worker = Worker(settings, "w-test", models=(predictor, detector))

    async def send(s: int) -> None:
        client = redis_client.async_client(settings)
        store = ShareStore(client, settings)
        msgs = messages_at(fleet, s, T0_S)
        for m in msgs:
            if m["cav_id"] == "cav-1":
                m["t"] = round(T0_S + (s - 3) * 0.1, 1)
        await store.apply([ShareMessage(**m) for m in msgs if s >= 3 or m["cav_id"] != "cav-1"])
        await client.aclose()

    for s in range(fleet.x_m.shape[0]):
        asyncio.run(send(s))
        drain(worker, settings)
    alarms = service_alarms(settings)
    if gate_m:
        assert alarms == set()
    else:
        assert len(alarms) >= 5  # what the gate is for


def test_an_idle_regions_targets_expire_with_the_forget_window(redis_url: str, artifacts: Path) -> None:
    """Privacy: a region that stops getting data keeps its targets' ids, statistics and last positions
    no longer than the forget window (the next commit would drop them all), not the whole state TTL;
    the publication marks outlive the states (a redone step must find its mark); alarms expire."""
    settings = make_settings(redis_url, artifacts, state_ttl_s=600, target_forget_steps=300, alarms_ttl_s=900)
    assert settings.region_data_ttl_s == 30.0
    fleet = build_fleet(steps=90, abnormal_at=60, seed=1)
    predictor, detector = load_models(settings)
    ingest(settings, fleet)
    drain(Worker(settings, "w-ttl", models=(predictor, detector)), settings)
    client = redis.Redis.from_url(redis_url)
    regions = committed_regions(client, settings.partitions)
    assert regions
    for region in regions:
        p = keys.partition_of(region, settings.partitions)
        for key in (keys.region_state(p, region), keys.region_track(p, region), keys.region_index(p)):
            assert 0 < client.pttl(key) <= 30_000, key
    for region, step in regions.items():  # each region's publication mark: its committed step
        assert int(client.get(keys.published_mark(region))) == step
        assert 30_000 < client.pttl(keys.published_mark(region)) <= 600_000
    assert client.xlen(keys.ALARMS) > 0 and 0 < client.pttl(keys.ALARMS) <= 900_000


def test_a_region_the_index_forgot_leaves_the_halos(redis_url: str, artifacts: Path) -> None:
    """The active regions are what the index holds now (they were only ever added to, so halo reads
    and the prune threshold grew with every tile the fleet had ever crossed)."""
    settings = make_settings(redis_url, artifacts, partitions=1)
    client = redis.Redis.from_url(redis_url)
    client.zadd(keys.region_index(0), {"836_-1446": 5, "836_-1445": 5})
    worker = Worker(settings, "w-active", models=load_models(settings))
    worker._refresh_active()
    assert worker.halo("836_-1446") == ["836_-1446", "836_-1445"]
    client.zrem(keys.region_index(0), "836_-1445")  # quiet past the forget window: the commit forgot it
    worker._active_at = 0.0  # the next refresh is due
    worker._refresh_active()
    assert worker.active == {"836_-1446"} and worker.halo("836_-1446") == ["836_-1446"]


def test_the_commit_forgets_regions_idle_past_the_forget_window(redis_url: str) -> None:
    """The partition's region index drops regions whose last commit is older than the new step minus
    the forget window (GET /v1/targets walks the index); data-only regions (-1) stay."""
    from services.lua import ScriptCall, run_scripts
    from services.worker import COMMIT_LUA

    client = redis.Redis.from_url(redis_url)
    index = keys.region_index(0)
    client.zadd(index, {"r-old": 100, "r-waiting": -1, "r-recent": 900})
    argv = ["-1", "1000", b"blob", 60_000, "r-new", "400"]  # new step 1000, forget window 600
    assert run_scripts(client, [ScriptCall(COMMIT_LUA, [keys.region_state(0, "r-new"), index], argv)]) == [1]
    assert dict(client.zrange(index, 0, -1, withscores=True)) == {
        b"r-waiting": -1.0, b"r-recent": 900.0, b"r-new": 1000.0}


def test_worker_live_steps_match_backlog(redis_url: str, artifacts: Path) -> None:
    """Fed step by step (as live data arrive) the worker finds exactly what it finds on a backlog."""
    settings = make_settings(redis_url, artifacts)
    fleet = build_fleet(steps=100, abnormal_at=60, seed=3)
    predictor, detector = load_models(settings)
    expected_alarms, _ = offline_reference(fleet, predictor, detector)
    worker = Worker(settings, "w-live", models=(predictor, detector))
    for s in range(fleet.x_m.shape[0]):
        ingest(settings, fleet, range(s, s + 1))
        drain(worker, settings)
    assert service_alarms(settings) == expected_alarms
    assert expected_alarms, "the abnormal driver must be detected"


def test_redelivered_steps_are_not_counted_twice(redis_url: str, artifacts: Path) -> None:
    """Committed steps whose entries come back (a crash before XACK) change nothing."""
    settings = make_settings(redis_url, artifacts)
    fleet = build_fleet(steps=90, abnormal_at=60, seed=1)
    predictor, detector = load_models(settings)
    ingest(settings, fleet)
    worker = Worker(settings, "w-a", models=(predictor, detector))
    drain(worker, settings)
    before_alarms = redis.Redis.from_url(redis_url).xlen(keys.ALARMS)
    before = committed_counts(settings, detector)
    client = redis.Redis.from_url(redis_url)
    # replay every due entry as if never acknowledged
    for p in range(settings.partitions):
        stream = keys.due_stream(p)
        for _id, fields in client.xrange(stream):
            client.xadd(stream, fields)
    drain(worker, settings)
    assert client.xlen(keys.ALARMS) == before_alarms
    assert committed_counts(settings, detector) == before
    assert float(client.hget(keys.STATS, "late_steps")) > 0


def test_two_workers_split_partitions(redis_url: str, artifacts: Path) -> None:
    settings = make_settings(redis_url, artifacts, partitions=8)
    models = load_models(settings)
    a = Worker(settings, "w-1", models=models)
    b = Worker(settings, "w-2", models=models)
    a.rebalance()
    b.rebalance()
    a.rebalance()  # a now sees b alive and gives half back
    b.rebalance()
    assert a.owned | b.owned == set(range(8))
    assert not a.owned & b.owned
    assert len(a.owned) == len(b.owned) == 4
    a.shutdown()
    b._rebalance_at = 0
    b.rebalance()
    assert b.owned == set(range(8))


def test_a_worker_behind_never_carries_rows_back_from_a_region_ahead(redis_url: str, artifacts: Path) -> None:
    """Two workers, the fleet's two tiles one each (5 partitions), the second started only once the first
    has worked off its whole tile without waiting for it (`handoff_wait_ms` 0). The second then meets
    the targets that will cross into the first tile already there at later steps: it must not take
    those rows back into the past (each would count its later updates twice). Crossings between
    workers that are out of step may lose samples (documented), never count one twice."""
    settings = make_settings(redis_url, artifacts, partitions=5, handoff_wait_ms=0)
    fleet = build_fleet(steps=120, abnormal_at=None, origin=(-72.2540, 41.8077))
    predictor, detector = load_models(settings)
    ahead, behind = (Worker(settings, f"w-{i}", models=(predictor, detector)) for i in range(2))
    for _ in range(2):
        ahead.rebalance()
        behind.rebalance()
    ingest(settings, fleet)
    client = redis_client.sync_client(settings)
    deadline = time.monotonic() + 30
    while due_backlog(client, ahead.owned) and time.monotonic() < deadline:
        ahead.run_once()
    drain(behind, settings)
    copies = 0
    for region in committed_regions(client, settings.partitions):
        step, blob = client.hmget(keys.region_state(keys.partition_of(region, 5), region), ["step", "blob"])
        state, _ = RegionState.from_blob(int(step), blob, detector)
        for i in range(len(state.ids)):
            # every target is there from step 0: by its last step it can have had this many errors
            possible = max(0, int(state.last_step[i]) - STEP0 - WARM_STEPS + 1)
            assert int(state.det["n_updates"][i]) <= possible, (region, state.ids[i])
            copies += 1
    assert copies > fleet.x_m.shape[1]  # the crossing targets have a copy in each tile


@pytest.mark.parametrize("first", [0, 1], ids=["worker-0-first", "worker-1-first"])
def test_two_workers_in_step_hand_over_with_the_predictions_of_the_other(
    redis_url: str, artifacts: Path, first: int
) -> None:
    """Two workers, the fleet's two tiles one each, fed step by step; at each step one of them works
    before the other has made its predictions (its waiting predictions of n - 2 are made only by
    its wave n). The worker whose tile the fleet enters must hold its step n back until the other's
    predictions of n - 2 are stored (before: the other's commit of n - 1 let it go ahead, the
    prediction was absent and cached as such, and the crossing targets' errors there were lost), so
    together they find exactly what one offline pass finds, in either order."""
    settings = make_settings(redis_url, artifacts, partitions=5, worker_block_ms=5)  # a read with nothing new
    fleet = build_fleet(steps=120, abnormal_at=70, origin=(-72.2540, 41.8077))
    predictor, detector = load_models(settings)
    expected_alarms, expected_counts = offline_reference(fleet, predictor, detector)
    workers = [Worker(settings, f"w-{i}", models=(predictor, detector)) for i in range(2)]
    for _ in range(2):
        for w in workers:
            w.rebalance()
    assert workers[0].owned and workers[1].owned
    order = [workers[first], workers[1 - first], workers[first]]
    for s in range(fleet.x_m.shape[0]):
        ingest(settings, fleet, range(s, s + 1))
        for w in order:
            w.run_once()
    drain_together(workers, settings)
    assert_handed_over_exactly(workers, settings, detector, expected_alarms, expected_counts)


def _live_run(redis_url: str, artifacts: Path, rogue: bool) -> tuple[dict[str, int], float, int]:
    """A fleet's steps 0-54 dated on the real clock (step 50 is now), fed in two parts 0.6 s apart
    (longer than `reorder_wait_ms`, so a step ahead is not waited for as out of order), with (rogue)
    one message of a CAV whose clock runs 3 s fast among the first part. Returns the committed
    counts, the late steps, and the region's last committed step."""
    client = redis.Redis.from_url(redis_url)
    client.flushdb()
    settings = make_settings(redis_url, artifacts, partitions=1, max_clock_skew_s=30.0)  # a live clock
    fleet = build_fleet(steps=55, abnormal_at=None)
    models = load_models(settings)
    t0_s = round(time.time() - 5.0, 1)

    def feed(steps: range, extra: list[dict]) -> None:
        async def go() -> None:
            redis_async = redis_client.async_client(settings)
            store = ShareStore(redis_async, settings)
            for s in steps:
                await store.apply([ShareMessage(**m) for m in messages_at(fleet, s, t0_s)])
            if extra:
                await store.apply([ShareMessage(**m) for m in extra])
            await redis_async.aclose()

        asyncio.run(go())

    fast = messages_at(fleet, 54, t0_s)[0] | {"cav_id": "fast-clock", "seq": 1, "sensed": []}
    fast["t"] = round(t0_s + 8.0, 1)  # step 80: 3 s ahead of the server clock
    feed(range(0, 45), [fast] if rogue else [])
    worker = Worker(settings, "w-live-clock", models=models)
    until = time.monotonic() + 0.6
    while time.monotonic() < until:
        worker.run_once()  # everything due is worked off; the rogue step, ahead, waits for its time
    feed(range(45, 55), [])
    drain(worker, settings)
    worker.stats.flush(client)
    region = client.zrange(keys.region_index(0), 0, -1)[0].decode()
    last = int(client.hget(keys.region_state(0, region), "step")) - round(t0_s * 10)
    return committed_counts(settings, models[1]), float(client.hget(keys.STATS, "late_steps") or 0), last


def test_a_message_dated_ahead_waits_for_its_step_instead_of_blinding_the_region(
    redis_url: str, artifacts: Path
) -> None:
    """On a live clock (the skew check on) a message dated 3 s ahead (a fast CAV clock; the API
    refuses more than `max_clock_ahead_s`, the worker must not depend on it) is not committed before
    its step comes: the other CAVs' reports of the steps before it are detected as without it
    (before: its step was committed once the reorder wait ran out, and steps 45-54 of every other
    CAV came late, undetected)."""
    control, control_late, control_last = _live_run(redis_url, artifacts, rogue=False)
    counts, late, last = _live_run(redis_url, artifacts, rogue=True)
    assert (late, last) == (0.0, 80) and (control_late, control_last) == (0.0, 54)
    assert counts == control and max(counts.values()) > 0


def test_a_step_is_held_for_another_workers_predictions_until_they_exist(
    redis_url: str, artifacts: Path
) -> None:
    """The neighbour region, another worker's, committed n - 1 and had data at n - 2: the step waits
    for its predictions of n - 2, and goes as soon as a prediction blob is there, an empty one too
    (what a shed step leaves: without it every border step waited handoff_wait_ms, and with
    shedding on was shed in turn, for good)."""
    settings = make_settings(redis_url, artifacts, partitions=4, handoff_wait_ms=60_000)
    region, neighbour = "1000_2000", "1000_2001"
    mine, theirs = keys.partition_of(region, 4), keys.partition_of(neighbour, 4)
    assert mine != theirs
    client = redis.Redis.from_url(redis_url)
    worker = Worker(settings, "w-hold", models=load_models(settings))
    worker.owned = {mine}
    worker.active, worker._active_at = {region, neighbour}, time.monotonic() + 3600
    n = STEP0 + 100
    client.zadd(keys.region_index(theirs), {neighbour: n - 1})
    for step in (n - 2, n - 1):
        client.set(keys.step_mark(theirs, neighbour, step), 1)
    item = Item(mine, region, n, 0)
    assert worker._hold_back([item]) == [] and worker.held_for_another_worker
    client.set(keys.region_pred(theirs, neighbour, n - 2), PredBlob.empty().to_blob())
    assert worker._hold_back([item]) == [item]


def test_a_cav_whose_clock_runs_fast_on_every_step_blinds_nothing(redis_url: str, artifacts: Path) -> None:
    """A fleet fed at 10 Hz on the real clock, with one CAV reporting every step 0.9 s ahead (within
    the API's 1 s): its early report opens each step's due entry, so the step was committed (grace
    from that arrival) before any on-time report of it existed, and nothing was detected; and with
    a lag cap of 0.5 s the wait for the step's own time counted as lag, so every step was shed. Now
    the same errors are counted as without it."""
    import threading

    def run(rogue: bool) -> tuple[float, float]:
        client = redis.Redis.from_url(redis_url)
        client.flushdb()
        settings = make_settings(redis_url, artifacts, partitions=1, max_clock_skew_s=30.0,
                                 due_grace_ms=10, worker_max_lag_s=0.5)
        fleet = build_fleet(steps=40, abnormal_at=None)
        worker = Worker(settings, "w-fast-clock", models=load_models(settings))
        stop = threading.Event()

        def work() -> None:
            while not stop.is_set():
                worker.run_once()

        thread = threading.Thread(target=work)
        thread.start()
        t0 = round(time.time() + 0.5, 1)

        async def feed() -> None:
            redis_async = redis_client.async_client(settings)
            store = ShareStore(redis_async, settings)
            for i in range(40):
                await asyncio.sleep(max(0.0, t0 + i * 0.1 - time.time()))  # each step at its time
                messages = messages_at(fleet, i, t0)
                if rogue and i + 9 < 40:  # the fast CAV reports step i + 9 now
                    fast = messages[0] | {"cav_id": "fast-clock", "seq": i + 1, "sensed": []}
                    messages.insert(0, fast | {"t": round(t0 + (i + 9) * 0.1, 1)})
                await store.apply([ShareMessage(**m) for m in messages])
            await redis_async.aclose()

        try:
            asyncio.run(feed())
            deadline = time.monotonic() + 10
            while due_backlog(client, [0]) and time.monotonic() < deadline:
                time.sleep(0.05)
        finally:
            stop.set()
            thread.join(10)
        worker.stats.flush(client)
        return tuple(float(client.hget(keys.STATS, k) or 0) for k in ("errors_counted", "shed_steps"))

    control, fast = run(False), run(True)
    assert control[0] > 0 and control[1] == 0
    assert fast == control


def test_the_worker_counts_and_restarts_a_state_of_another_calibration(
    artifacts: Path, redis_url: str
) -> None:
    """The wiring of the rule above: a region state committed by a worker with other f and g is
    loaded at zero by this one and counted in hv:stats (`hvwatch_worker_states_restarted`)."""
    settings = make_settings(redis_url, artifacts)
    predictor, detector = load_models(settings)
    other = CuSum(threshold=detector.threshold, mu0=0.1, sigma0=0.2, mu1=0.9, sigma1=0.5)
    st = RegionState.empty(other)
    st.ids, st.det = ["a"], other.init(1)
    st.det["w"][:] = [3.0]
    st.last_step, st.first_step, st.last_alarm = np.array([10]), np.array([1]), np.array([-1])
    st.z_lon, st.z_lat = np.array([1.0]), np.array([3.0])
    client = redis.Redis.from_url(redis_url)
    region = "r-test"
    partition = keys.partition_of(region, settings.partitions)
    client.hset(keys.region_state(partition, region), mapping={"step": 10, "blob": st.to_blob(other, region)})
    worker = Worker(settings, "w-recal", models=(predictor, detector))
    for _ in range(2):  # counted each load, logged once
        loaded = worker._load_states([(partition, region)])[region]
        np.testing.assert_array_equal(loaded.det["w"], [0.0])
        assert loaded.ids == ["a"] and loaded.step == 10
    worker.stats.flush(client)
    assert float(client.hget(keys.STATS, "states_restarted")) == 2.0
    assert worker.restarted_regions == {region}
    client.hset(keys.region_state(partition, region), "blob", st.to_blob(detector, region))
    assert worker._load_states([(partition, region)])[region].det["w"].tolist() == [3.0]  # same f, g: kept


class _StaleWorker(Worker):
    """A worker that read its regions' states before another worker committed past them (a slow one,
    past its lease): `_load_states` answers with the states as they were at `snapshot`."""

    def __init__(self, *args, snapshot: dict[str, tuple[bytes, bytes]], **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.snapshot = snapshot

    def _load_states(self, regions: list[tuple[int, str]]) -> dict[str, RegionState]:
        return {r: self._state_from_blob(r, int(self.snapshot[r][0]), self.snapshot[r][1])
                for _p, r in regions}


def test_a_refused_commit_stops_the_region_in_that_batch(redis_url: str, artifacts: Path) -> None:
    """Worker A read a region at step 49 and processes 50-52 while worker B has committed up to 59:
    A's commit of 50 is refused, and 51 and 52, decided by B, are neither detected nor committed
    again (before: detected on the reloaded state at 59 and committed, counting two steps twice
    and moving the region back to 52)."""
    settings = make_settings(redis_url, artifacts, partitions=1)
    fleet = build_fleet(steps=60, abnormal_at=None)
    models = load_models(settings)
    client = redis.Redis.from_url(redis_url)
    ingest(settings, fleet, range(0, 50))
    b = Worker(settings, "w-b", models=models)
    drain(b, settings)
    regions = [r.decode() for r in client.zrange(keys.region_index(0), 0, -1)]
    snapshot = {r: tuple(client.hmget(keys.region_state(0, r), ["step", "blob"])) for r in regions}
    ingest(settings, fleet, range(50, 60))
    drain(b, settings)
    counts = committed_counts(settings, models[1])
    steps = {r: client.hget(keys.region_state(0, r), "step") for r in regions}
    alarms = client.xlen(keys.ALARMS)
    a = _StaleWorker(settings, "w-a", models=models, snapshot=snapshot)
    a._refresh_active()
    a.process([Item(0, r, STEP0 + s, 0) for r in regions for s in (50, 51, 52)])
    assert {r: client.hget(keys.region_state(0, r), "step") for r in regions} == steps
    assert committed_counts(settings, models[1]) == counts
    assert client.xlen(keys.ALARMS) == alarms
    a.stats.flush(client)
    assert float(client.hget(keys.STATS, "late_steps")) == 2 * len(regions)  # 51 and 52 of each region


def test_a_commit_never_moves_a_region_back(redis_url: str) -> None:
    """COMMIT_LUA refuses a step that is not after the stored one, even from the step it holds."""
    client = redis.Redis.from_url(redis_url)
    script = client.register_script(COMMIT_LUA.source)
    state, index = keys.region_state(0, "r"), keys.region_index(0)
    assert script(keys=[state, index], args=["-1", "10", b"x", 60_000, "r", "0"]) == 1
    assert script(keys=[state, index], args=["10", "10", b"y", 60_000, "r", "0"]) == 0
    assert script(keys=[state, index], args=["10", "9", b"y", 60_000, "r", "0"]) == 0
    assert client.hmget(state, ["step", "blob"]) == [b"10", b"x"]
    assert script(keys=[state, index], args=["10", "11", b"z", 60_000, "r", "0"]) == 1


def test_a_refused_commit_whose_state_is_gone_goes_on_from_empty(redis_url: str, artifacts: Path) -> None:
    """The state expired (or was flushed) between the read and the commit: the reload finds nothing
    and the region starts again from an empty state (before: int(None) stopped the worker)."""
    settings = make_settings(redis_url, artifacts, partitions=1)
    fleet = build_fleet(steps=60, abnormal_at=None)
    models = load_models(settings)
    client = redis.Redis.from_url(redis_url)
    ingest(settings, fleet, range(0, 50))
    drain(Worker(settings, "w-b", models=models), settings)
    regions = [r.decode() for r in client.zrange(keys.region_index(0), 0, -1)]
    snapshot = {r: tuple(client.hmget(keys.region_state(0, r), ["step", "blob"])) for r in regions}
    for r in regions:
        client.delete(keys.region_state(0, r))
    a = _StaleWorker(settings, "w-a", models=models, snapshot=snapshot)
    a._refresh_active()
    a.process([Item(0, r, STEP0 + s, 0) for r in regions for s in (50, 51)])
    assert {r: int(client.hget(keys.region_state(0, r), "step")) for r in regions} == {
        r: STEP0 + 51 for r in regions
    }


def test_unreadable_blobs_restart_the_region_instead_of_stopping_the_worker(
    redis_url: str, artifacts: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A committed state, track state or prediction blob that does not decode (corrupt, or written
    by an incompatible version) is counted and logged; the region restarts at zero from the stored
    step and goes on (before: the worker raised, the entry stayed pending, and every worker taking
    the partition over stopped on it in turn)."""
    settings = make_settings(redis_url, artifacts, partitions=1)
    fleet = build_fleet(steps=80, abnormal_at=None)
    models = load_models(settings)
    client = redis.Redis.from_url(redis_url)
    ingest(settings, fleet, range(0, 50))
    worker = Worker(settings, "w-corrupt", models=models)
    drain(worker, settings)
    regions = [r.decode() for r in client.zrange(keys.region_index(0), 0, -1)]
    before = committed_counts(settings, models[1])
    for r in regions:
        client.hset(keys.region_state(0, r), "blob", b"\x07not a state")
        client.set(keys.region_track(0, r), b"\x00\x00\x00\x00")
        client.set(keys.region_pred(0, r, STEP0 + 49), b"garbage")
    worker = Worker(settings, "w-next", models=models)  # nothing cached: everything read from Redis
    ingest(settings, fleet, range(50, 80))
    drain(worker, settings)
    assert {r: int(client.hget(keys.region_state(0, r), "step")) for r in regions} == {
        r: STEP0 + 79 for r in regions
    }
    after = committed_counts(settings, models[1])
    assert 0 < max(after.values()) <= 30 < max(before.values()) + 30  # restarted at step 50, not resumed
    worker.stats.flush(client)
    assert float(client.hget(keys.STATS, "states_unreadable")) == len(regions)
    assert float(client.hget(keys.STATS, "blobs_unreadable")) >= 2 * len(regions)
    assert "committed state is unreadable" in capsys.readouterr().err


def test_a_held_step_is_counted_once_however_long_it_waits(redis_url: str, artifacts: Path) -> None:
    """held_steps counts region steps held back for a neighbour, not the polls while they wait
    (found by a review: one step held for handoff_wait_ms counted ~2,500, one per 2 ms poll)."""
    from services.worker import Item

    settings = make_settings(redis_url, artifacts)
    worker = Worker(settings, "w-held", models=load_models(settings))
    client = redis.Redis.from_url(redis_url)
    region, neighbour, step = "1000_2000", "1000_2001", STEP0 + 100
    p = keys.partition_of(neighbour, settings.partitions)
    client.zadd(keys.region_index(p), {neighbour: step - 5})  # behind: not committed at n - 1
    client.set(keys.step_mark(p, neighbour, step - 1), 1)  # but it has data there
    worker.active = {region, neighbour}
    items = [Item(keys.partition_of(region, settings.partitions), region, step, 0)]
    for _ in range(20):
        assert worker._hold_back(items) == []
    worker.stats.flush(client)
    assert float(client.hget(keys.STATS, "held_steps")) == 1.0
    client.zadd(keys.region_index(p), {neighbour: step - 1})  # the neighbour caught up
    assert worker._hold_back(items) == items and not worker.held_counted
    # a partition given up while one of its steps is held: its held entries go with it
    client.zadd(keys.region_index(p), {neighbour: step - 5})
    assert worker._hold_back(items) == [] and worker.held_since and worker.held_counted
    worker._drop_partition(items[0].partition)
    assert not worker.held_since and not worker.held_counted


def _running_behind(m: pytest.MonkeyPatch, worker: Worker, behind_s: float) -> None:
    """The worker's clock `behind_s` ahead of Redis's (and kept there): due entries look that much
    older to it, as to a worker that far behind its work."""
    m.setattr(worker.clock, "sync", lambda client: None)
    m.setattr(worker.clock, "offset_ms", behind_s * 1000.0)


def test_an_overloaded_worker_sheds_late_steps_and_resumes(redis_url: str, artifacts: Path,
                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    """With worker_max_lag_s, region steps older than that are committed as they stand (counted, not
    detected, not predicted, no alarm); the next fresh steps are detected again, with errors from the
    third on (the first two find no prediction), on windows that still hold the shed steps' data."""
    settings = make_settings(redis_url, artifacts, worker_max_lag_s=10.0)
    fleet = build_fleet(steps=100, abnormal_at=None)
    predictor, detector = load_models(settings)
    worker = Worker(settings, "w-shed", models=(predictor, detector))
    client = redis.Redis.from_url(redis_url)
    ingest(settings, fleet, range(0, 60))
    with monkeypatch.context() as m:
        _running_behind(m, worker, 12.0)  # 12 s behind: above the lag, below obs_ttl
        drain(worker, settings)
    worker.stats.flush(client)
    shed = float(client.hget(keys.STATS, "shed_steps"))
    regions = committed_regions(client, settings.partitions)
    assert shed >= 60 and float(client.hget(keys.STATS, "region_steps")) == shed
    assert set(regions.values()) == {STEP0 + 59} and not client.xlen(keys.ALARMS)
    assert all(n == 0 for n in committed_counts(settings, detector).values())  # nothing detected
    # nor predicted: each shed step has an empty prediction blob (another worker's neighbour holds its
    # border steps back until the blob is there: without one it waited, shed those too, and so on)
    preds = [client.get(k) for k in client.scan_iter(match="*pred*")]
    assert len(preds) == shed and all(PredBlob.from_blob(b).ids == [] for b in preds)
    # delivered again (as after a crash before XACK), still too late: not fused or predicted either
    # (found by a review: the redelivery did the full work of the shed steps)
    for p in range(settings.partitions):
        if client.exists(keys.due_stream(p)):
            client.xgroup_setid(keys.due_stream(p), keys.GROUP, id="0")
    with monkeypatch.context() as m:
        _running_behind(m, worker, 12.0)
        drain(worker, settings)
    worker.stats.flush(client)
    assert float(client.hget(keys.STATS, "late_steps")) == shed  # each one seen again, as late
    assert all(PredBlob.from_blob(client.get(k)).ids == [] for k in client.scan_iter(match="*pred*"))
    assert set(committed_regions(client, settings.partitions).values()) == {STEP0 + 59}
    ingest(settings, fleet, range(60, 100))
    drain(worker, settings)
    worker.stats.flush(client)
    assert float(client.hget(keys.STATS, "shed_steps")) == shed  # fresh steps: none shed
    assert client.hget(keys.STATS, "expired_steps") is None
    counts = committed_counts(settings, detector)
    # steps 60..99 detected; errors from step 62 on (its prediction was made at 60): 38 per HV at most
    assert set(committed_regions(client, settings.partitions).values()) == {STEP0 + 99}
    assert max(counts.values()) == 38 and sum(counts.values()) >= 38 * 10


@pytest.mark.parametrize(("origin_lon", "speed_mps"), [(-72.2540, 25.0), (179.9988, 3.0)],
                         ids=["connecticut", "antimeridian"])
def test_worker_matches_offline_reference_with_noisy_reports(redis_url: str, artifacts: Path,
                                                             origin_lon: float, speed_mps: float) -> None:
    """PROTOCOL noise level 4 (mean 0.6 m, SD 0.4 m per coordinate and report): still exact agreement.

    At the antimeridian (the seam ~100 m into a slow fleet) some HVs' reports of one step straddle
    lon 180 (179.99999.. and -179.99999..): their mean must be taken across the seam, not via lon 0."""
    settings = make_settings(redis_url, artifacts)
    fleet = build_fleet(steps=110, abnormal_at=70, seed=2, noise_mean_m=0.6, noise_sd_m=0.4,
                        origin=(origin_lon, 41.8077), speed_mps=speed_mps)
    predictor, detector = load_models(settings)
    expected_alarms, expected_counts = offline_reference(fleet, predictor, detector)
    ingest(settings, fleet)
    worker = Worker(settings, "w-noisy", models=(predictor, detector))
    drain(worker, settings)
    assert service_alarms(settings) == expected_alarms
    counts = committed_counts(settings, detector)
    assert {k: v for k, v in counts.items() if v} == {k: v for k, v in expected_counts.items() if v}
    assert sum(expected_counts.values()) > 500


@pytest.mark.slow
def test_a_step_arriving_after_its_successor_is_waited_for(redis_url: str, artifacts: Path) -> None:
    """Under load the API may apply step n+1's request before step n's: the worker waits for n."""
    settings = make_settings(redis_url, artifacts, reorder_wait_ms=300, worker_block_ms=2)
    fleet = build_fleet(steps=100, abnormal_at=60, seed=7)
    predictor, detector = load_models(settings)
    expected_alarms, expected_counts = offline_reference(fleet, predictor, detector)
    worker = Worker(settings, "w-reorder", models=(predictor, detector))
    order = []
    for s in range(0, fleet.x_m.shape[0] - 1, 2):
        order += [s + 1, s]  # every pair swapped
    for s in order:
        ingest(settings, fleet, range(s, s + 1))
        for _ in range(3):
            worker.run_once()
    drain(worker, settings)
    client = redis.Redis.from_url(redis_url)
    # only a region's very first step cannot be waited for (nothing says a step is missing yet)
    n_regions = len(committed_regions(client, settings.partitions))
    assert float(client.hget(keys.STATS, "late_steps") or 0) <= n_regions
    assert service_alarms(settings) == expected_alarms


@pytest.mark.parametrize("noise", [(0.0, 0.0), (0.3, 0.2)])
def test_worker_with_the_shipped_meatp_matches_offline(redis_url: str, noise: tuple[float, float]) -> None:
    """The shipped ONNX MEATP and its shipped detector calibration, live against the offline reference."""
    from services.paths import ARTIFACTS_DIR

    settings = make_settings(
        redis_url, ARTIFACTS_DIR, predictor="meatp", noise_level=0 if noise == (0.0, 0.0) else 1
    )
    fleet = build_fleet(steps=110, abnormal_at=70, seed=4, noise_mean_m=noise[0], noise_sd_m=noise[1])
    predictor, detector = load_models(settings)
    assert type(predictor).__name__ == "OnnxPredictor"
    expected_alarms, expected_counts = offline_reference(fleet, predictor, detector)
    ingest(settings, fleet)
    drain(Worker(settings, "w-meatp", models=(predictor, detector)), settings)
    assert service_alarms(settings) == expected_alarms
    counts = committed_counts(settings, detector)
    assert {k: v for k, v in counts.items() if v} == {k: v for k, v in expected_counts.items() if v}
    assert any(name == "hv-0" and step >= 70 for name, step in expected_alarms)  # the swerve is caught


def test_predictions_waiting_when_the_worker_dies_are_recomputed(redis_url: str, artifacts: Path) -> None:
    """A batch's entries are acknowledged only once its predictions are stored: a worker lost while
    they wait leaves the entries pending, and the next owner recomputes the predictions (the detector
    steps are already committed), so the result is the uninterrupted one."""
    settings = make_settings(redis_url, artifacts, worker_batch_max=3)
    fleet = build_fleet(steps=100, abnormal_at=60, seed=6)
    predictor, detector = load_models(settings)
    expected_alarms, expected_counts = offline_reference(fleet, predictor, detector)
    ingest(settings, fleet)
    client = redis.Redis.from_url(redis_url)
    lost = Worker(settings, "w-lost", models=(predictor, detector))
    while not (lost.run_once() and lost.pending and lost.pending[-1].step - STEP0 >= 40):
        pass  # a few batches in, with targets to predict (3 s of history)
    waiting = lost.pending[-1]
    for it in waiting.items:
        assert not client.exists(keys.region_pred(it.partition, it.region, it.step))
    assert waiting.acks, "the batch's entries wait for its predictions"
    for partition, ids in waiting.acks.items():  # delivered, never acknowledged
        for entry_id in ids:
            assert client.xpending_range(keys.due_stream(partition), keys.GROUP, entry_id, entry_id, 1)
    # the worker is gone: its leases and heartbeat expire
    client.zrem(keys.WORKERS, lost.name)
    client.delete(*[keys.lease(p) for p in range(settings.partitions)])
    drain(Worker(settings, "w-next", models=(predictor, detector)), settings)
    assert service_alarms(settings) == expected_alarms
    counts = committed_counts(settings, detector)
    assert {k: v for k, v in counts.items() if v} == {k: v for k, v in expected_counts.items() if v}


@pytest.mark.parametrize("defer", [True, False], ids=["deferred", "at-once"])
def test_due_steps_are_detected_before_waiting_predictions(redis_url: str, artifacts: Path,
                                                           defer: bool) -> None:
    """`worker_defer_predictions`: a step that falls due is detected and committed before the
    predictions of the step before it are made (they are needed only two steps later); the result
    is the same either way."""
    settings = make_settings(redis_url, artifacts, worker_defer_predictions=defer)
    fleet = build_fleet(steps=50, abnormal_at=None, seed=8)
    predictor, detector = load_models(settings)
    _, expected_counts = offline_reference(fleet, predictor, detector)
    worker = Worker(settings, "w-defer", models=(predictor, detector))
    client = redis.Redis.from_url(redis_url)

    def committed_step() -> int:
        return max(committed_regions(client, settings.partitions).values()) - STEP0

    def predicted(step: int) -> bool:
        regions = list(committed_regions(client, settings.partitions))
        return any(client.exists(keys.region_pred(keys.partition_of(r, settings.partitions), r, STEP0 + step))
                   for r in regions)

    last = 40  # targets have 3 s of history from step 30 on: there is something to predict
    ingest(settings, fleet, range(0, last))
    drain(worker, settings)
    ingest(settings, fleet, range(last, last + 1))
    while committed_step() < last:
        worker.run_once()
    assert predicted(last) != defer
    ingest(settings, fleet, range(last + 1, last + 2))
    while committed_step() < last + 1:
        worker.run_once()
    assert predicted(last) != defer and predicted(last + 1) != defer  # both still waiting when deferred
    ingest(settings, fleet, range(last + 2, fleet.x_m.shape[0]))
    drain(worker, settings)
    assert predicted(last) and predicted(last + 1)
    counts = committed_counts(settings, detector)
    assert {k: v for k, v in counts.items() if v} == {k: v for k, v in expected_counts.items() if v}


def test_the_vehicle_interner_reset_mid_run_changes_nothing(redis_url: str, artifacts: Path,
                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    """The worker's vehicle-id interner is replaced past `INTERNER_MAX_IDS` ids (its memory bound),
    here after every batch: the waiting predictions' snapshots held codes of the old one (found by a
    review: IndexError at the first reset, and every replacement worker the same), so they are made
    first and the caches holding codes dropped. The result is still exactly the offline one."""
    import services.worker as worker_module

    monkeypatch.setattr(worker_module, "INTERNER_MAX_IDS", 5)
    settings = make_settings(redis_url, artifacts, worker_batch_max=7)
    fleet = build_fleet(steps=100, abnormal_at=60, seed=9)
    predictor, detector = load_models(settings)
    expected_alarms, expected_counts = offline_reference(fleet, predictor, detector)
    ingest(settings, fleet)
    worker = Worker(settings, "w-interner", models=(predictor, detector))
    drain(worker, settings)
    assert worker.interner_resets > 20
    assert service_alarms(settings) == expected_alarms and expected_alarms
    counts = committed_counts(settings, detector)
    assert {k: v for k, v in counts.items() if v} == {k: v for k, v in expected_counts.items() if v}


def test_an_idle_worker_forgets_the_positions_it_cached(redis_url: str, artifacts: Path) -> None:
    """Found by an SRE review: the raw reports, fused steps and vehicle ids a worker caches were only
    pruned while it had work, so after the traffic stopped they stayed in its memory for good. Idle
    past obs_ttl_s (their copies in Redis expired), it drops them; work that comes later is read
    from Redis again and the result is still exactly the offline one."""
    settings = make_settings(redis_url, artifacts)
    fleet = build_fleet(steps=100, abnormal_at=60, seed=3)
    predictor, detector = load_models(settings)
    expected_alarms, _counts = offline_reference(fleet, predictor, detector)
    worker = Worker(settings, "w-idle", models=(predictor, detector))
    ingest(settings, fleet, range(0, 50))
    drain(worker, settings)
    worker.run_once()
    assert worker.tiles and worker.fused and worker.interner.names  # not idle long enough yet
    worker._worked_at -= settings.obs_ttl_s + 1  # as if obs_ttl_s had passed without work
    worker.run_once()
    assert not (worker.tiles or worker.fused or worker.preds or worker.interner.names)
    ingest(settings, fleet, range(50, 100))  # (in Redis the first 50 steps are still there here)
    drain(worker, settings)
    assert service_alarms(settings) == expected_alarms and ("hv-0", 61) in expected_alarms


def test_a_busy_worker_keeps_no_raw_report_far_behind_its_newest_step(redis_url: str,
                                                                       artifacts: Path) -> None:
    """Found by a privacy review: the raw reports and fused steps a worker caches were cut back only
    once the caches held 4 x 31 x 9 entries per active region, so a busy worker kept positions for
    ~110 s, Redis only for obs_ttl_s (15 s). They are cut back by age now, within `raw_cache_steps()`
    of the newest step processed (4.6-5.6 s); the vehicle ids it interned are dropped once per forget
    window (they had stayed until 200,000 were interned); the result is still exactly the offline one."""
    settings = make_settings(redis_url, artifacts, target_forget_steps=100)
    fleet = build_fleet(steps=400, abnormal_at=300, seed=4)
    predictor, detector = load_models(settings)
    expected_alarms, _counts = offline_reference(fleet, predictor, detector)
    worker = Worker(settings, "w-busy", models=(predictor, detector))
    oldest_behind = []
    for start in range(0, 400, 50):
        ingest(settings, fleet, range(start, start + 50))
        drain(worker, settings)
        cached = [step for _key, step in [*worker.tiles, *worker.fused]]
        if cached:  # (none just after the interner's reset)
            oldest_behind.append(max(cached) - min(cached))
    assert max(oldest_behind) <= Worker.raw_cache_steps() < 60
    assert len(oldest_behind) >= 5 and worker.interner_resets >= 2, worker.interner_resets  # 400 > 3 x 100
    assert service_alarms(settings) == expected_alarms and ("hv-0", 301) in expected_alarms


def test_the_worker_says_when_redis_writes_its_data_to_disk(redis_url: str, artifacts: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    """Once per server met (its first round, and a Redis restarted with another run_id): the raw
    positions would outlive their TTLs in an RDB or AOF file (`redis_client.disk_persistence`)."""
    settings = make_settings(redis_url, artifacts)
    client = redis.Redis.from_url(redis_url)
    worker = Worker(settings, "w-disk", models=load_models(settings))
    worker.run_round()
    assert "writes its data" not in capsys.readouterr().err
    client.config_set("save", "3600 1")
    try:
        worker.run_round()
        assert "writes its data" not in capsys.readouterr().err  # the same server: checked once
        worker.redis_run_ids = frozenset({"another run"})  # as at a reconnect to a restarted Redis
        worker.away_since, worker.away_kind = time.monotonic(), "unreachable"
        worker.run_round()
        said = capsys.readouterr().err
    finally:
        client.config_set("save", "")
    assert "w-disk: redis writes its data to disk, RDB snapshots (save '3600 1')" in said


def test_quiet_streams_lose_their_old_entries_on_time(redis_url: str, artifacts: Path) -> None:
    """Found by a privacy review: the alarm stream and the due streams were trimmed by age only when an
    entry was added, so once they went quiet their oldest entries lived until the key expired,
    alarms_ttl_s (state_ttl_s) after the LAST entry: up to twice the documented lifetime. A worker
    trims them by age every TRIM_EVERY_S."""
    settings = make_settings(redis_url, artifacts, alarms_ttl_s=60, state_ttl_s=120)
    client = redis.Redis.from_url(redis_url)
    worker = Worker(settings, "w-trim", models=load_models(settings))
    worker.run_once()  # takes the partitions over (and trims: nothing yet)
    now_ms = int(client.time()[0]) * 1000
    streams = {keys.ALARMS: 60_000, keys.due_stream(0): 120_000}
    for stream, lifetime_ms in streams.items():
        client.xadd(stream, {"f": "old"}, id=f"{now_ms - lifetime_ms - 2_000}-0")
        client.xadd(stream, {"f": "young"}, id=f"{now_ms - lifetime_ms + 30_000}-0")
    client.xgroup_setid(keys.due_stream(0), keys.GROUP, "$")  # read already: only their age matters
    worker.run_once()
    assert len(client.xrange(keys.ALARMS)) == 2  # not before TRIM_EVERY_S
    worker._trim_at = 0.0
    worker.run_once()
    for stream in streams:
        assert [f[b"f"] for _id, f in client.xrange(stream)] == [b"young"], stream


def test_one_alarm_per_episode_when_asked(redis_url: str, artifacts: Path) -> None:
    """With alarm_episode_gap_s a target's alarm less than that long after its previous one is counted
    but not published (the soak test: 14 alarms per alarmed target filled the 100,000-alarm cap in 40
    minutes, under the 1 h a `since` resume is promised): exactly the offline alarms that start an
    episode, every target's first among them."""
    settings = make_settings(redis_url, artifacts, alarm_episode_gap_s=1.0)
    fleet = build_fleet(steps=160, abnormal_at=60, seed=5)
    predictor, detector = load_models(settings)
    every_alarm, _counts = offline_reference(fleet, predictor, detector)
    previous: dict[str, int] = {}
    episodes = set()
    for target, step in sorted(every_alarm, key=lambda a: a[1]):
        if target not in previous or step - previous[target] > 10:
            episodes.add((target, step))
        previous[target] = step
    assert len(episodes) < len(every_alarm)  # (the fleet's abnormal vehicle alarms step after step)
    ingest(settings, fleet)
    worker = Worker(settings, "w-episodes", models=(predictor, detector))
    drain(worker, settings)
    assert service_alarms(settings) == episodes
    assert {t for t, _s in episodes} == {t for t, _s in every_alarm}


def _ride_out_refused_writes(
    redis_url: str, artifacts: Path, capsys: pytest.CaptureFixture[str], seed: int,
    refuse: Callable[[redis.Redis], Any], accept: Callable[[redis.Redis], Any],
) -> str:
    """A worker with the last steps' predictions waiting when Redis starts refusing every write
    (`refuse`), until it accepts them again (`accept`): the worker must not raise, and nothing may be
    lost: its predictions refused, their entries were not acknowledged either (an XACK may pass where
    a SET does not), so the next owner redoes them and finds exactly the offline result. Returns what
    the first worker logged meanwhile."""
    settings = make_settings(redis_url, artifacts)
    fleet = build_fleet(steps=100, abnormal_at=70, seed=seed)
    predictor, detector = load_models(settings)
    expected_alarms, expected_counts = offline_reference(fleet, predictor, detector)
    client = redis.Redis.from_url(redis_url)
    ingest(settings, fleet, range(0, 60))
    first = Worker(settings, "w-refused", models=(predictor, detector))
    while first.buffer or not first.pending:  # every step detected, the last ones' predictions waiting
        first.run_once()
    assert first.pending[-1].acks
    capsys.readouterr()
    refuse(client)
    try:
        for _ in range(6):  # its waiting predictions, then its heartbeat (a pipeline's ZADD), refused
            assert first.run_round() > 0
    finally:
        accept(client)
    assert first.run_round() == 0
    err = capsys.readouterr().err
    first.shutdown()
    ingest(settings, fleet, range(60, 100))
    drain(Worker(settings, "w-next", models=(predictor, detector)), settings)
    assert service_alarms(settings) == expected_alarms and expected_alarms
    counts = committed_counts(settings, detector)
    assert {k: v for k, v in counts.items() if v} == {k: v for k, v in expected_counts.items() if v}
    return err


def test_a_redis_out_of_memory_is_ridden_out_like_an_outage(redis_url: str, artifacts: Path,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    """Redis at its maxmemory (noeviction) refuses writes: the worker waits for it like for an outage
    (found by a review: OutOfMemoryError from the first EVALSHA or pipeline killed it, and every
    replacement in turn), logs once that it began, naming maxmemory, and once that it ended, and
    nothing is lost (`_ride_out_refused_writes`)."""
    from services.worker import out_of_memory

    def refuse(client: redis.Redis) -> None:
        client.config_set("maxmemory-policy", "noeviction")
        client.config_set("maxmemory", 1)  # every write refused from here on

    err = _ride_out_refused_writes(redis_url, artifacts, capsys, 10, refuse,
                                   lambda client: client.config_set("maxmemory", 0))
    assert err.count("redis out of memory") == 1 and "maxmemory" in err, err
    assert err.count("redis accepts writes again after") == 1, err
    # the same reply wrapped by an older server's script error is recognised by its text
    assert out_of_memory(redis.ResponseError(
        "Error running script (call to f_0): @user_script:5: -OOM command not allowed when used memory "
        "> 'maxmemory'."))
    assert not out_of_memory(redis.ResponseError("WRONGTYPE Operation against a key"))


def test_a_redis_that_turned_replica_is_ridden_out_like_an_outage(redis_url: str, artifacts: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    """A worker whose Redis URL names a node a failover made a replica gets READONLY on every write
    (MISCONF alike, for a failed RDB save): it waited for nothing and died, and every replacement in
    turn (helper-40's review). It waits now, says so once, naming HVWATCH_REDIS_URL, and loses
    nothing once the node takes writes again (`_ride_out_refused_writes`)."""
    from services.worker import read_only

    # a replica of a primary that is not there refuses writes; NO ONE makes it a primary again
    err = _ride_out_refused_writes(redis_url, artifacts, capsys, 11,
                                   lambda client: client.replicaof("127.0.0.1", 1),
                                   lambda client: client.replicaof("NO", "ONE"))
    assert err.count("redis refuses writes") == 1 and "HVWATCH_REDIS_URL" in err, err
    assert err.count("redis accepts writes again after") == 1, err
    assert read_only(redis.ResponseError("MISCONF Redis is configured to save RDB snapshots, but ..."))
    assert not read_only(redis.ResponseError("WRONGTYPE Operation against a key"))


def test_alarms_refused_out_of_memory_are_not_lost_to_a_commit_accepted_after_them(
    redis_url: str, artifacts: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Redis at its maxmemory, with keys expiring, accepts some writes and refuses others: the
    publication of a wave's alarms refused, a commit of the same pipeline accepted after it would
    leave a step decided whose alarms never went out (a committed step is not detected again). So a
    wave with alarms commits only once its publication is in. Simulated around the real scripts:
    the first pipeline that publishes alarms has its publication refused and the rest applied."""
    import services.worker as worker_module
    from services.worker import PUBLISH_LUA

    settings = make_settings(redis_url, artifacts)
    fleet = build_fleet(steps=100, abnormal_at=70, seed=10)
    predictor, detector = load_models(settings)
    expected_alarms, _ = offline_reference(fleet, predictor, detector)
    ingest(settings, fleet)
    real_run_scripts = worker_module.run_scripts
    refused = []

    def publication_refused(client, calls):
        if not refused and calls[0].script is PUBLISH_LUA and "target_id" in calls[0].args:
            refused.append(len(calls) - 1)
            real_run_scripts(client, calls[1:])
            raise redis.exceptions.OutOfMemoryError("command not allowed when used memory > 'maxmemory'.")
        return real_run_scripts(client, calls)

    monkeypatch.setattr(worker_module, "run_scripts", publication_refused)
    worker = Worker(settings, "w-flap", models=(predictor, detector))
    deadline = time.monotonic() + 30
    while due_backlog(redis.Redis.from_url(redis_url), range(settings.partitions)) or worker.buffer:
        worker.run_round()
        assert time.monotonic() < deadline
    assert service_alarms(settings) == expected_alarms
    assert refused == [0]  # the alarms' publication went alone


def test_partition_ownership_changes_are_logged_once_each(redis_url: str, artifacts: Path,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    """One line per transition: a partition taken over, given up to another worker by rank, or lost
    by a worker paused past its lease (found by a review: a take-over said only "reclaimed N" and
    only with something pending, a resumed worker that had lost its leases said nothing); none per
    renewal, nor for partitions taken again, leases kept, after an outage."""
    settings = make_settings(redis_url, artifacts, partitions=4, lease_ttl_ms=1000)
    models = load_models(settings)
    a, b = Worker(settings, "w-a", models=models), Worker(settings, "w-b", models=models)

    def lines() -> list[str]:
        return [line.split("] ", 1)[1] for line in capsys.readouterr().err.splitlines()]

    a.rebalance()
    assert lines() == [f"w-a: took partition {p} over" for p in range(4)]
    for _ in range(3):  # renewals
        a.rebalance()
    a.forget_in_flight()  # as after an outage: everything taken again, the leases kept
    a.rebalance()
    assert a.owned == {0, 1, 2, 3} and lines() == []
    b.rebalance()  # no lease free yet
    a.rebalance()  # it sees b alive: half of the partitions are b's by rank
    b.rebalance()
    assert lines() == ["w-a: gave partition 1 up (another's by rank among 2 live workers)",
                       "w-a: gave partition 3 up (another's by rank among 2 live workers)",
                       "w-b: took partition 1 over", "w-b: took partition 3 over"]
    # a pauses past its lease TTL (its heartbeat and leases expire): b takes everything over
    time.sleep(0.6)
    b.rebalance()  # (renewed half-way, as it does every third of a lease)
    time.sleep(0.5)
    b.rebalance()
    assert lines() == ["w-b: took partition 0 over", "w-b: took partition 2 over"]
    a.rebalance()  # resumed: its leases are b's now
    assert a.owned == set()
    assert lines() == [
        f"w-a: lost partition {p}: its lease lapsed (this worker paused or cut off longer than 1000 ms), "
        "held by w-b now" for p in (0, 2)]
    a.rebalance()
    b.shutdown()
    assert lines() == ["w-b: gave partitions 0, 1, 2, 3 up (stopping)"]


def test_a_take_over_removes_the_consumers_of_workers_gone(redis_url: str, artifacts: Path,
                                                           monkeypatch: pytest.MonkeyPatch,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    """Every worker start names a new consumer of the due streams' group: a take-over deletes the
    others idle past DEAD_CONSUMER_IDLE_LEASES lease TTLs with nothing pending (found by a review:
    never deleted, one more per partition at every restart), never this worker's nor a live one."""
    import services.worker as worker_module

    monkeypatch.setattr(worker_module, "DEAD_CONSUMER_IDLE_LEASES", 1.0)  # 0.5 s: lease_ttl_ms 500
    settings = make_settings(redis_url, artifacts, partitions=1, lease_ttl_ms=500)
    worker = Worker(settings, "w-new", models=load_models(settings))
    fleet = build_fleet(steps=10, abnormal_at=None)
    ingest(settings, fleet)
    client = redis.Redis.from_url(redis_url)
    stream = keys.due_stream(0)
    client.xgroup_create(stream, keys.GROUP, id="0")
    for name in ("w-gone-1", "w-gone-2", "w-gone-pending"):  # earlier workers, each reading entries
        for entry_id, _fields in client.xreadgroup(keys.GROUP, name, {stream: ">"}, count=2)[0][1]:
            if name != "w-gone-pending":  # its entries are left pending: reclaimed by the take-over
                client.xack(stream, keys.GROUP, entry_id)
    time.sleep(0.6)  # idle past the bound
    (entry_id, _fields), = client.xreadgroup(keys.GROUP, "w-live", {stream: ">"}, count=1)[0][1]
    client.xack(stream, keys.GROUP, entry_id)  # another worker, reading just now
    capsys.readouterr()
    worker.rebalance()
    consumers = {c["name"].decode() for c in client.xinfo_consumers(stream, keys.GROUP)}
    assert consumers == {"w-live", "w-new"}
    assert ("took partition 0 over: reclaimed 2 pending entries (XAUTOCLAIM); removed 3 consumers of "
            "workers gone (idle over 0.5 s, nothing pending)") in capsys.readouterr().err
    drain(worker, settings)  # and the work goes on


@pytest.mark.parametrize("noticed", [True, False], ids=["outage-noticed", "restart-unnoticed"])
def test_a_redis_restart_that_lost_the_data_is_said(tmp_path: Path, artifacts: Path, noticed: bool,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    """A Redis restarted without its data (the service's keeps nothing on disk) restarts every
    detector state at zero: the worker says so once, at the reconnect (its run_id changed and the
    due streams' consumer group is gone), or when it finds the group missing if it never saw the
    outage (found by a review: only "reachable again after 0.5 s"); then it goes on as on a new
    Redis. A Redis that answers as before (same run_id) is no restart."""
    from redis_servers import start_redis_server

    proc, port = start_redis_server(tmp_path)
    try:
        settings = make_settings(f"redis://127.0.0.1:{port}/0", artifacts, partitions=2)
        fleet = build_fleet(steps=80, abnormal_at=None, seed=11)
        predictor, detector = load_models(settings)
        worker = Worker(settings, "w-restart", models=(predictor, detector))
        ingest(settings, fleet, range(0, 40))
        while due_backlog(redis.Redis(port=port), range(2)) or worker.buffer or worker.pending:
            worker.run_round()
        worker.forget_in_flight()  # an outage of the same server: not a restart
        worker.away_since = time.monotonic()
        assert worker.run_round() == 0
        proc.terminate()
        proc.wait(10)
        if noticed:
            assert worker.run_round() > 0  # unreachable
        proc, _ = start_redis_server(tmp_path, port=port)
        if not noticed:  # its connections made again before it used them (a client that retries)
            worker.client.connection_pool.disconnect()
        ingest(settings, fleet, range(40, 80))
        drain_rounds = 0
        while due_backlog(redis.Redis(port=port), range(2)) or worker.buffer or worker.pending:
            worker.run_round()
            drain_rounds += 1
            assert drain_rounds < 10_000
        err = capsys.readouterr().err
        assert err.count("redis restarted and lost its data") == 1, err
        assert err.count("redis unavailable") == noticed and err.count("consumer group missing") == 0, err
        assert "redis restarted (new run_id) with its data" not in err
        counts = committed_counts(settings, detector)
        assert 0 < max(counts.values()) <= 40 - 2  # restarted at step 40 (errors from step 42 on)
    finally:
        proc.terminate()
        proc.wait(10)


def test_each_regions_publication_mark_expires_on_its_own(redis_url: str) -> None:
    """A region's mark of its newest published step lives its TTL (`state_ttl_s`) after the region's
    last publication, however long other regions go on publishing (found by a review: one hash
    field per region ever active, the whole hash's TTL renewed by any region's publication); a
    step at or below a live mark is never published again."""
    from services.lua import ScriptCall, run_scripts
    from services.worker import PUBLISH_LUA

    client = redis.Redis.from_url(redis_url)

    def publish(region: str, step: int, marks_ttl_ms: int) -> list:
        argv: list = [1000, marks_ttl_ms, 3_600_000, 1, step, 1, 2, "target_id", f"{region}-{step}"]
        marks = [keys.ALARMS, keys.published_mark(region)]
        return run_scripts(client, [ScriptCall(PUBLISH_LUA, marks, argv)])[0]

    assert publish("r-quiet", 100, 1000) != [0]
    for step in range(100, 105):  # another region goes on publishing
        assert publish("r-busy", step, 60_000) != [0]
    assert publish("r-quiet", 100, 1000) == [0] and publish("r-busy", 104, 60_000) == [0]
    assert 0 < client.pttl(keys.published_mark("r-quiet")) <= 1000  # not renewed by r-busy
    time.sleep(1.1)  # past r-quiet's TTL
    assert not client.exists(keys.published_mark("r-quiet"))
    assert int(client.get(keys.published_mark("r-busy"))) == 104
    assert not client.exists("hv:{g}:published")  # the former one hash of every region's mark


def test_the_worker_notes_roads_narrower_than_its_models_training_roads(redis_url: str) -> None:
    """Said once, by the worker (not by `up` and the API loading the same models), and what it means."""
    from services.worker import lane_width_note

    assert lane_width_note(Settings(redis_url=redis_url)) is None  # the shipped models' 3.5 m roads
    note = lane_width_note(Settings(redis_url=redis_url, lane_width_m=3.0))
    assert note is not None and "HVWATCH_LANE_WIDTH_M = 3 m" in note and "trained on 3.5 m lanes" in note
    assert "neighbours are chosen on the roads served" in note


@pytest.mark.parametrize("host_off_s", [-5.0, 5.0])
def test_a_worker_whose_host_clock_is_off_keeps_time_by_redis(redis_url: str, artifacts: Path,
                                                               host_off_s: float) -> None:
    """Arrival times are Redis's (the ingest script's TIME); a worker host clock 5 s off misdated
    every alarm's emitted_ms and every heartbeat by 5 s (a 0.5 s skew in a time review: latency
    figures 35 ms while subscribers waited 0.5 s more, and each worker saw its own set of live ones)."""
    settings = make_settings(redis_url, artifacts)
    fleet = build_fleet(steps=120, abnormal_at=70)
    ingest(settings, fleet)
    predictor, detector = load_models(settings)
    worker = Worker(settings, "w-test", models=(predictor, detector))
    worker.clock.wall_s = lambda: time.time() + host_off_s
    worker.rebalance()
    drain(worker, settings)
    client = redis_client.sync_client(settings)
    alarms = client.xrange(keys.ALARMS)
    assert alarms
    for entry_id, fields in alarms:
        stream_ms = int(entry_id.split(b"-")[0])  # Redis's clock when the alarm was added
        assert abs(int(fields[b"emitted_ms"]) - stream_ms) < 1000
        assert 0 <= int(fields[b"emitted_ms"]) - int(fields[b"obs_ms"]) < 60_000  # the backlog's age
    seconds, _micros = client.time()
    (heartbeat,) = client.zrange(keys.WORKERS, 0, -1, withscores=True)
    assert abs(heartbeat[1] / 1000.0 - seconds) < 2.0


def test_a_step_whose_first_report_came_a_little_early_waits_only_for_on_grid_sampling(
    redis_url: str, artifacts: Path
) -> None:
    """A report 1 ms before its step's grid time (a CAV clock 1 ms fast) held the step to its end
    (+50 ms): samples are on the grid within HVWATCH_T_GRID_TOLERANCE_S now, so the last on-time
    sample of the step is taken by grid time + that."""
    from services.worker import DueEntry

    settings = make_settings(redis_url, artifacts, max_clock_skew_s=30.0, t_grid_tolerance_s=0.02)
    predictor, detector = load_models(settings)
    worker = Worker(settings, "w-early", models=(predictor, detector))
    step = STEP0 + 5
    step_ms = step * 100
    assert worker._not_before_ms(step, DueEntry([b"1-0"], step_ms + 7)) == step_ms + 7  # on time
    assert worker._not_before_ms(step, DueEntry([b"1-0"], step_ms - 1)) == step_ms + 20
    assert worker._not_before_ms(step, DueEntry([b"1-0"], step_ms - 900)) == step_ms + 20  # 0.9 s fast
    anytime = Worker(make_settings(redis_url, artifacts, max_clock_skew_s=30.0, t_grid_tolerance_s=0.05),
                     "w-any", models=(predictor, detector))
    assert anytime._not_before_ms(step, DueEntry([b"1-0"], step_ms - 1)) == step_ms + 50  # the step's end
