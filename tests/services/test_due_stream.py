"""A partition's due stream expiring while the worker runs (the partition went quiet past
state_ttl_s): the worker makes its consumer group again and goes on exactly."""

from __future__ import annotations

import asyncio
import json
import time
from pathlib import Path

import redis
from service_fleet import build_fleet, messages_at, offline_reference

from api.schemas import ShareMessage
from services import keys, redis_client
from services.ingest import ShareStore
from services.settings import Settings
from services.worker import Worker, load_models

T0_S = 1_765_600_000.0
STEP0 = round(T0_S * 10)


def _ingest(settings: Settings, fleet, steps: range) -> None:
    async def go() -> None:
        client = redis_client.async_client(settings)
        store = ShareStore(client, settings)
        for s in steps:
            await store.apply([ShareMessage(**m) for m in messages_at(fleet, s, T0_S)])
        await client.aclose()

    asyncio.run(go())


def _drain(worker: Worker, client: redis.Redis, settings: Settings) -> None:
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        worker.run_once()
        waiting = 0
        for p in range(settings.partitions):
            stream = keys.due_stream(p)
            if client.exists(stream):
                groups = client.xinfo_groups(stream)
                waiting += sum(int(g["pending"]) + int(g.get("lag") or 0) for g in groups) if groups else 1
        if waiting == 0 and not worker.buffer and not worker.pending:
            return
    raise AssertionError("the worker did not drain the due streams in time")


def _expiring_setup(redis_url: str, tmp_path: Path, **overrides):
    doc = {"schema": "hvwatch.detector/1",
           "noise_levels": {"0": {"cusum": {"mu0": 0.05, "sigma0": 0.05, "mu1": 1.0, "sigma1": 0.5}}}}
    (tmp_path / "highway-cv.detector.json").write_text(json.dumps(doc))
    settings = Settings(redis_url=redis_url, predictor="cv", artifacts_dir=tmp_path, max_clock_skew_s=0,
                        due_grace_ms=0, partitions=4, **overrides)
    fleet = build_fleet(steps=120, abnormal_at=70)
    predictor, detector = load_models(settings)
    expected_alarms, _counts = offline_reference(fleet, predictor, detector)
    client = redis.Redis.from_url(redis_url)
    worker = Worker(settings, "w-expiry", models=(predictor, detector))
    _ingest(settings, fleet, range(0, 60))
    _drain(worker, client, settings)
    # those with entries expire (the worker makes the others, empty, for its consumer group)
    streams = [keys.due_stream(p) for p in range(settings.partitions) if client.xlen(keys.due_stream(p))]
    assert streams and all(0 < client.pttl(s) <= settings.state_ttl_s * 1000 for s in streams)
    return settings, fleet, expected_alarms, client, worker, streams


def _second_half_alarms(settings: Settings, fleet, client: redis.Redis,
                        worker: Worker) -> set[tuple[str, int]]:
    _ingest(settings, fleet, range(60, 120))
    _drain(worker, client, settings)
    return {(f[b"target_id"].decode(), int(f[b"step"]) - STEP0) for _i, f in client.xrange(keys.ALARMS)}


def test_the_worker_goes_on_when_a_due_stream_expired(redis_url: str, tmp_path: Path) -> None:
    settings, fleet, expected_alarms, client, worker, streams = _expiring_setup(redis_url, tmp_path)
    for stream in streams:  # as if state_ttl_s had passed in silence (the data keys live on here)
        client.delete(stream)
    alarms = _second_half_alarms(settings, fleet, client, worker)
    assert alarms == expected_alarms and ("hv-0", 71) in alarms


def test_the_worker_goes_on_when_a_due_stream_expires_during_its_blocking_read(
        redis_url: str, tmp_path: Path) -> None:
    """An idle worker blocks in XREADGROUP; a stream expiring then answers UNBLOCKED (not NOGROUP), which
    had stopped the worker and with it `hvwatch up`, after any ten quiet minutes."""
    settings, fleet, expected_alarms, client, worker, streams = _expiring_setup(
        redis_url, tmp_path, worker_block_ms=3000)
    assert not worker.buffer and not worker.pending  # so the next read blocks
    for stream in streams:
        client.pexpire(stream, 200)
    started = time.monotonic()
    assert worker.run_once() == 0
    assert time.monotonic() - started < 2.5  # woken by the expiry, not by the block's end
    for stream in streams:  # made again with the consumer group
        assert [g["name"] for g in client.xinfo_groups(stream)] == [keys.GROUP.encode()]
    alarms = _second_half_alarms(settings, fleet, client, worker)
    assert alarms == expected_alarms and ("hv-0", 71) in alarms
