"""A real `hvwatch worker` killed with SIGKILL mid-batch: after a restart nothing is lost or counted twice.

The victim runs with the fault-injection pause between committing a batch's detector state and
acknowledging its due entries (the window where a crash leaves committed-but-pending entries), and
is SIGKILLed inside it. A second worker process takes the partitions over (leases expire), takes
the orphaned entries with XAUTOCLAIM, and finishes. The alarms and every target's detector state
must equal those of an uninterrupted run of the same input.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import redis
from service_fleet import build_fleet, committed_regions
from test_worker import artifacts as artifacts  # noqa: F401  (fixture)
from test_worker import committed_counts, drain, ingest, make_settings, service_alarms

from services import keys
from services.paths import REPO_ROOT
from services.regions import RegionState
from services.worker import Worker, load_models


def worker_process(settings, name: str, log: Path, **env_extra: str) -> subprocess.Popen:
    env = dict(os.environ)
    env.update(
        {
            "HVWATCH_REDIS_URL": settings.redis_url,
            "HVWATCH_PREDICTOR": settings.predictor,
            "HVWATCH_ARTIFACTS_DIR": str(settings.artifacts_dir),
            "HVWATCH_PARTITIONS": str(settings.partitions),
            "HVWATCH_DUE_GRACE_MS": "0",
            "HVWATCH_LEASE_TTL_MS": "1000",
            "HVWATCH_WORKER_BATCH_MAX": "3",
        }
    )
    env.update(env_extra)
    return subprocess.Popen(
        [sys.executable, "-m", "services.cli", "worker", "--name", name],
        cwd=REPO_ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=log.open("w"),
    )


def wait_for(predicate, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")


def pending_total(client: redis.Redis, partitions: int) -> int:
    total = 0
    for p in range(partitions):
        if client.exists(keys.due_stream(p)):
            total += sum(int(g["pending"]) for g in client.xinfo_groups(keys.due_stream(p)))
    return total


def region_steps(client: redis.Redis, settings) -> dict[str, int]:
    return committed_regions(client, settings.partitions)


@pytest.mark.slow
def test_sigkill_mid_batch_loses_nothing_and_counts_nothing_twice(
    redis_url: str, artifacts, tmp_path
) -> None:
    settings = make_settings(redis_url, artifacts)
    client = redis.Redis.from_url(redis_url)
    fleet = build_fleet(steps=120, abnormal_at=70, seed=5)
    predictor, detector = load_models(settings)

    # the reference: the same input, never interrupted
    ingest(settings, fleet)
    drain(Worker(settings, "reference", models=(predictor, detector)), settings)
    want_alarms = service_alarms(settings)
    want_counts = committed_counts(settings, detector)
    want_steps = region_steps(client, settings)
    assert ("hv-0", 71) in want_alarms

    client.flushall()
    ingest(settings, fleet)
    victim_log = tmp_path / "victim.log"
    victim = worker_process(settings, "victim", victim_log, HVWATCH_WORKER_FAULT_PAUSE_S="0.5")
    try:
        # let it commit a few batches; kill it inside a pause (committed, not yet acknowledged)
        wait_for(lambda: victim_log.read_text().count("fault pause") >= 3, 60, "the victim's third batch")
        time.sleep(0.1)
        victim.send_signal(signal.SIGKILL)
        victim.wait(timeout=10)
    finally:
        if victim.poll() is None:
            victim.kill()
    orphans = pending_total(client, settings.partitions)
    assert orphans > 0, "the kill must leave delivered, unacknowledged entries"
    partial = region_steps(client, settings)
    assert partial and all(partial[r] < want_steps[r] for r in partial)  # killed mid-way

    survivor_log = tmp_path / "survivor.log"
    survivor = worker_process(settings, "survivor", survivor_log)
    try:

        def done() -> bool:
            lag = 0
            for p in range(settings.partitions):
                if client.exists(keys.due_stream(p)):
                    lag += sum(
                        int(g["pending"]) + int(g.get("lag") or 0)
                        for g in client.xinfo_groups(keys.due_stream(p))
                    )
            return lag == 0 and region_steps(client, settings) == want_steps

        wait_for(done, 60, "the survivor to finish the work")
    finally:
        survivor.send_signal(signal.SIGTERM)
        survivor.wait(timeout=20)
    log = survivor_log.read_text()
    assert "XAUTOCLAIM" in log and "reclaimed" in log
    assert float(client.hget(keys.STATS, "reclaimed")) >= orphans
    assert float(client.hget(keys.STATS, "late_steps") or 0) > 0  # committed steps seen again, skipped
    # no step lost, none counted twice: exactly the uninterrupted run's alarms and detector counts
    assert service_alarms(settings) == want_alarms
    assert committed_counts(settings, detector) == want_counts
    for region in want_steps:
        step, blob = client.hmget(
            keys.region_state(keys.partition_of(region, settings.partitions), region), ["step", "blob"]
        )
        assert int(step) == want_steps[region]
        RegionState.from_blob(int(step), blob, detector)  # decodes: nothing corrupted
