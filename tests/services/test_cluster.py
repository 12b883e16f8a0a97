"""Redis Cluster: slot discipline and routing, and alarms published once per region step.

Two clusters: one node holding every slot, talked to with a plain client (such a node refuses any
request whose keys lie in two slots, CROSSSLOT, exactly as a many-node cluster does: the slot rule
alone), and three nodes through redis-py's RedisCluster (`HVWATCH_REDIS_CLUSTER=1`: the routing
too). The API's share: `tests/api/test_on_cluster.py`.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest
import redis
from redis_servers import serve_all_slots, start_redis_server
from service_fleet import build_fleet, committed_regions, offline_reference
from test_worker import (  # noqa: F401 (artifacts: a fixture)
    artifacts,
    assert_handed_over_exactly,
    committed_counts,
    drain,
    drain_together,
    due_backlog,
    ingest,
    make_settings,
    service_alarms,
)

from services import keys, redis_client
from services import worker as worker_module
from services.lua import ScriptCall, run_scripts
from services.redis_client import cluster_enabled
from services.worker import PUBLISH_LUA, Worker, load_models

T0_S = 1_765_600_000.0
STEP0 = round(T0_S * 10)


def test_the_cluster_node_refuses_cross_slot_requests(redis_cluster_url: str, redis_url: str) -> None:
    """What the tests below rely on: a request across two slots fails on this server."""
    client = redis.Redis.from_url(redis_cluster_url)
    assert cluster_enabled(client)
    assert not cluster_enabled(redis.Redis.from_url(redis_url))
    with pytest.raises(redis.ResponseError, match="same slot"):
        client.eval("return 1", 2, keys.region_state(0, "a"), keys.ALARMS)
    with pytest.raises(redis.ResponseError, match="same slot"):
        client.xreadgroup("workers", "c", {keys.due_stream(0): ">", keys.due_stream(1): ">"})


CLUSTERS = {
    # a plain client on a one-node cluster: the slot rule without the routing
    "one-node": ("redis_cluster_url", False),
    # redis-py's RedisCluster on three nodes: partitions 0 and 1 on the third, 2 on the second (with
    # the alarm stream), 3 on the first
    "three-nodes": ("redis_cluster3_url", True),
}


def cluster_settings(request: pytest.FixtureRequest, kind: str, artifacts: Path, **extra):  # noqa: F811
    fixture, routed = CLUSTERS[kind]
    return make_settings(request.getfixturevalue(fixture), artifacts, redis_cluster=routed, **extra)


@pytest.mark.parametrize("kind", list(CLUSTERS))
def test_worker_matches_offline_reference_on_a_cluster(
    request: pytest.FixtureRequest, kind: str, artifacts: Path  # noqa: F811
) -> None:
    settings = cluster_settings(request, kind, artifacts)
    fleet = build_fleet(steps=120, abnormal_at=70, origin=(-72.2540, 41.8077))
    predictor, detector = load_models(settings)
    expected_alarms, _ = offline_reference(fleet, predictor, detector)
    ingest(settings, fleet)
    worker = Worker(settings, "w-cluster", models=(predictor, detector))
    drain(worker, settings)
    assert worker.cluster_mode is True  # it read the due streams one slot at a time
    assert service_alarms(settings) == expected_alarms
    assert len(committed_regions(redis_client.sync_client(settings), settings.partitions)) >= 2


def test_publish_script_publishes_a_region_step_once(redis_url: str) -> None:
    client = redis.Redis.from_url(redis_url)

    def publish(region: str, step: int, n: int) -> list:
        argv: list = [1000, 60_000, 3_600_000, 1, step, n]
        for i in range(n):
            argv.extend((4, "target_id", f"t{i}", "step", step))
        marks = [keys.ALARMS, keys.published_mark(region)]
        return run_scripts(client, [ScriptCall(PUBLISH_LUA, marks, argv)])[0]

    first = publish("r1", 100, 2)
    assert len(first) == 1 and len(first[0]) == 2
    assert publish("r1", 100, 2) == [0]  # the same step again (redone after a crash): not published
    assert publish("r1", 99, 1) == [0]  # an older step: published before, or never had alarms
    assert len(publish("r2", 100, 1)[0]) == 1  # another region's marks are its own
    assert len(publish("r1", 101, 1)[0]) == 1
    assert client.xlen(keys.ALARMS) == 4
    assert 0 < client.pttl(keys.published_mark("r1")) <= 60_000
    assert 0 < client.pttl(keys.ALARMS) <= 3_600_000  # the stream expires an hour after its last alarm


def test_publish_script_trims_alarms_older_than_their_lifetime(redis_url: str) -> None:
    """Privacy: an alarm (a target id and its position) leaves the stream after `alarms_ttl_s`,
    however few alarms there are (the length cap alone kept them for days)."""
    client = redis.Redis.from_url(redis_url)
    client.delete(keys.ALARMS, keys.published_mark("r1"))
    now_ms = int(client.time()[0]) * 1000
    for age_s in (7200, 5000, 3000, 10):  # alarms written that long ago (explicit ids = their times)
        client.xadd(keys.ALARMS, {"target_id": f"old-{age_s}"}, id=f"{now_ms - age_s * 1000}-0")
    argv: list = [100_000, 60_000, 3_600_000, 1, 5, 1, 2, "target_id", "new"]
    run_scripts(client, [ScriptCall(PUBLISH_LUA, [keys.ALARMS, keys.published_mark("r1")], argv)])
    kept = [f[b"target_id"].decode() for _id, f in client.xrange(keys.ALARMS)]
    assert kept == ["old-3000", "old-10", "new"]
    assert 0 < client.pttl(keys.ALARMS) <= 3_600_000


def test_a_crash_between_publish_and_commit_publishes_each_alarm_once(
    redis_url: str, artifacts: Path, monkeypatch: pytest.MonkeyPatch  # noqa: F811
) -> None:
    """The connection drops after the alarms of a wave are published and before its commits ran: the
    worker redoes those region steps from their redelivered entries and publishes nothing twice."""
    settings = make_settings(redis_url, artifacts)
    fleet = build_fleet(steps=120, abnormal_at=70, origin=(-72.2540, 41.8077))
    predictor, detector = load_models(settings)
    expected_alarms, _ = offline_reference(fleet, predictor, detector)
    ingest(settings, fleet)
    real_run_scripts = worker_module.run_scripts
    crashed = []

    def publish_then_drop(client, calls):
        if not crashed and calls and calls[0].script is PUBLISH_LUA and "target_id" in calls[0].args:
            crashed.append(int(calls[0].args[3]))  # its region steps, each with a commit to follow
            real_run_scripts(client, calls[:1])  # the alarms are out, the commits never run
            raise redis.ConnectionError("connection lost (test)")
        return real_run_scripts(client, calls)

    monkeypatch.setattr(worker_module, "run_scripts", publish_then_drop)
    worker = Worker(settings, "w-crash", models=(predictor, detector))
    deadline = time.monotonic() + 30
    while not crashed and time.monotonic() < deadline:
        try:
            worker.run_once()
        except redis.ConnectionError:
            worker.forget_in_flight()
    assert crashed and crashed[0] >= 1  # a wave with alarms and commits was cut in between
    drain(worker, settings)
    ids_and_alarms = [
        (f[b"target_id"].decode(), int(f[b"step"]) - STEP0)
        for _id, f in redis.Redis.from_url(redis_url).xrange(keys.ALARMS)
    ]
    assert len(ids_and_alarms) == len(set(ids_and_alarms))  # no alarm twice
    assert service_alarms(settings) == expected_alarms


def test_two_workers_on_three_nodes_match_the_offline_reference(
    redis_cluster3_url: str, artifacts: Path  # noqa: F811
) -> None:
    """Two workers share the partitions (leases on the cluster) while the fleet crosses a tile border:
    together they find exactly what one offline pass finds."""
    # 5 partitions: the fleet's two tiles fall in partitions 0 and 1, so one worker each
    settings = make_settings(redis_cluster3_url, artifacts, redis_cluster=True, partitions=5)
    fleet = build_fleet(steps=120, abnormal_at=70, origin=(-72.2540, 41.8077))
    predictor, detector = load_models(settings)
    expected_alarms, expected_counts = offline_reference(fleet, predictor, detector)
    workers = [Worker(settings, f"w-{i}", models=(predictor, detector)) for i in range(2)]
    for _ in range(2):
        for w in workers:
            w.rebalance()
    assert workers[0].owned and workers[1].owned and not workers[0].owned & workers[1].owned
    ingest(settings, fleet)
    drain_together(workers, settings)
    assert_handed_over_exactly(workers, settings, detector, expected_alarms, expected_counts)


def test_a_worker_rides_out_a_flushed_cluster(redis_cluster3_url: str, artifacts: Path) -> None:  # noqa: F811
    """A review: FLUSHALL on every node crashed every worker in cluster mode (its due streams are read
    in a pipeline there, whose NOGROUP error begins "Command # 2 (XREADGROUP ...)", which the worker did
    not recognise); on one server it re-creates its consumer groups and goes on."""
    from redis_servers import flush

    settings = make_settings(redis_cluster3_url, artifacts, redis_cluster=True, partitions=5)
    fleet = build_fleet(steps=40, abnormal_at=30, origin=(-72.2540, 41.8077))
    worker = Worker(settings, "w-flush", models=load_models(settings))
    worker.run_round()
    assert worker.owned == set(range(5))
    ingest(settings, fleet, range(10))
    drain(worker, settings)
    flush(redis_cluster3_url, cluster=True)
    ingest(settings, fleet, range(10, 40))
    drain(worker, settings)  # raised ResponseError (NOGROUP) at its first read after the flush
    assert committed_regions(redis_client.sync_client(settings), 5)


def test_the_worker_rides_out_a_cluster_without_its_slots(tmp_path: Path, artifacts: Path,  # noqa: F811
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    """The cluster loses the node serving the slots (here: the slots are taken off the one node,
    CLUSTERDOWN): the worker keeps running, and once they are served again it works the fleet off
    exactly as if nothing had happened. Its log says when the outage began and when it ended (it
    had one line per second of outage, with no time)."""
    (tmp_path / "redis").mkdir()
    proc, port = start_redis_server(tmp_path / "redis", cluster=True)
    node = redis.Redis(port=port)
    try:
        serve_all_slots(port)
        settings = make_settings(f"redis://127.0.0.1:{port}/0", artifacts)
        fleet = build_fleet(steps=120, abnormal_at=70, origin=(-72.2540, 41.8077))
        predictor, detector = load_models(settings)
        expected_alarms, _ = offline_reference(fleet, predictor, detector)
        worker = Worker(settings, "w-outage", models=(predictor, detector))
        met_the_outage = threading.Event()
        forget_in_flight = worker.forget_in_flight

        def note_and_forget() -> None:  # the worker's own handler, observed (called when it meets the outage)
            met_the_outage.set()
            forget_in_flight()

        worker.forget_in_flight = note_and_forget  # type: ignore[method-assign]
        thread = threading.Thread(target=worker.run, daemon=True)
        thread.start()
        time.sleep(0.3)
        node.execute_command("CLUSTER", "DELSLOTSRANGE", 0, 16383)
        with pytest.raises(redis.exceptions.ClusterDownError):
            node.get(keys.lease(0))
        # the worker meets CLUSTERDOWN (its lease renewal, its reads), and waits instead of dying
        assert met_the_outage.wait(30), "the worker never met the outage"
        time.sleep(0.2)
        assert thread.is_alive()
        serve_all_slots(port)
        ingest(settings, fleet)
        deadline = time.monotonic() + 60
        while due_backlog(node, range(settings.partitions)) and time.monotonic() < deadline:
            time.sleep(0.2)
        worker.stop_event.set()
        thread.join(timeout=20)
        assert service_alarms(settings) == expected_alarms
        err = capsys.readouterr().err
        began, ended = err.count("redis unavailable"), err.count("redis reachable again after")
        assert began == 1 and ended == 1, err  # one outage: one line as it begins, one as it ends
    finally:
        node.close()
        proc.terminate()
        proc.wait(timeout=10)
