"""What the processes on one Redis must agree on (`services.deployment`): the pure rules, then the
claims against a real Redis, a worker and the API included."""

from __future__ import annotations

import asyncio
import json
import time
from pathlib import Path

import httpx
import pytest
import redis
from inprocess_api import api_client
from redis_servers import start_redis_server

from services import keys
from services.deployment import (
    DeploymentConflict,
    alive_configs,
    config_conflict,
    config_differences,
    layout_conflict,
)
from services.settings import Settings
from services.worker import Worker, load_models


@pytest.fixture()
def artifacts(tmp_path: Path) -> Path:
    # a calibration of the constant-velocity predictor for every detector (test data, not shipped)
    section = {"cusum": {"mu0": 0.05, "sigma0": 0.05, "mu1": 1.0, "sigma1": 0.5},
               "mcusum": {"mu0": 0.05, "sigma0": 0.05, "candidates": [[1.0, 0.5], [1.2, 0.6]]},
               "glrt": {"mu0": 0.05, "sigma0": 0.05, "nu_m": 0.4, "delta_m": 0.2, "window": 20}}
    doc = {"schema": "hvwatch.detector/1", "scenario": "highway", "predictor": "cv",
           "noise_levels": {"0": section}}
    (tmp_path / "highway-cv.detector.json").write_text(json.dumps(doc))
    return tmp_path


def settings_of(redis_url: str, artifacts: Path, **extra) -> Settings:
    base = {"redis_url": redis_url, "predictor": "cv", "artifacts_dir": artifacts, "partitions": 4,
            "max_clock_skew_s": 0, "cav_tokens": "cav", "subscriber_tokens": "sub"}
    return Settings(**(base | extra))


def worker_of(settings: Settings, name: str) -> Worker:
    return Worker(settings, name, models=load_models(settings))


# ----------------------------------------------------------------------------- the pure rules


def test_the_configuration_in_force_is_the_first_live_workers() -> None:
    a = {"detector": "cusum", "alpha": 0.001, "joined_ms": 1_000, "heartbeat_ms": 9_000}
    b = {"detector": "mcusum", "alpha": 0.001, "joined_ms": 2_000, "heartbeat_ms": 9_100}
    c = {"detector": "cusum", "alpha": 0.001, "joined_ms": 3_000, "heartbeat_ms": 9_200}
    configs = {"w-a": a, "w-b": b, "w-c": c}
    reason = config_conflict("w-b", b, configs)
    assert reason is not None and reason.startswith("worker w-a (alive, joined first)")
    assert "HVWATCH_DETECTOR 'mcusum' here, 'cusum' there" in reason and "ALPHA" not in reason
    assert config_conflict("w-a", a, configs) is None  # the first stays
    assert config_conflict("w-c", c, configs) is None  # as the first: not refused for w-b's sake
    # joined in the same ms: by name, so exactly one of the two yields
    tie = {"w-a": {**a, "joined_ms": 5}, "w-b": {**b, "joined_ms": 5}}
    assert config_conflict("w-a", tie["w-a"], {"w-b": tie["w-b"]}) is None
    assert config_conflict("w-b", tie["w-b"], {"w-a": tie["w-a"]}) is not None
    assert config_conflict("w-b", b, {}) is None
    assert config_differences({**a, "joined_ms": 9, "heartbeat_ms": 1}, a) == []  # the process's own
    # a live worker that publishes nothing (an older version) cannot be checked: refused beside it
    assert "worker w-old (alive) publishes no configuration" in config_conflict("w-a", a, {}, ["w-old"])
    # alive by each worker's own heartbeat and lease, not the reader's
    live = alive_configs({"w-a": {**a, "lease_ttl_ms": 3000}, "w-b": {**b, "lease_ttl_ms": 100}}, 10_000)
    assert list(live) == ["w-a"]


def test_an_api_layout_conflict_names_each_setting_that_differs(artifacts: Path) -> None:
    settings = settings_of("redis://x", artifacts, region_deg=0.005)
    first = ("w-1", {"region_deg": 0.05, "partitions": 4, "joined_ms": 1})
    reason = layout_conflict(settings, first)
    assert reason is not None and "HVWATCH_REGION_DEG 0.005 here, 0.05 in worker w-1" in reason
    assert "HVWATCH_PARTITIONS 4 here" not in reason
    assert layout_conflict(settings, None) is None  # no worker alive: nothing reads its keys yet
    assert layout_conflict(settings_of("redis://x", artifacts), first) is None


# ----------------------------------------------------------------------------- against Redis


def test_a_worker_of_another_layout_refuses_to_start_and_takes_nothing(redis_url: str,
                                                                       artifacts: Path) -> None:
    client = redis.Redis.from_url(redis_url)
    old = worker_of(settings_of(redis_url, artifacts), "w-old")
    old.run_once()
    new = worker_of(settings_of(redis_url, artifacts, region_deg=0.005), "w-new")
    with pytest.raises(DeploymentConflict, match="HVWATCH_REGION_DEG 0.005 here, 0.05 there"):
        new.run_once()
    assert not new.owned and client.zrange(keys.WORKERS, 0, -1) == [b"w-old"]  # never registered
    assert client.hkeys(keys.WORKER_CONFIGS) == [b"w-old"]
    old.shutdown()


def test_a_worker_of_another_configuration_refuses_to_start_beside_a_live_one(redis_url: str,
                                                                              artifacts: Path) -> None:
    """Before: a cusum and an mcusum worker reset each other's statistics at every hand-over (515
    restarts in 90 s, 14 of 102 alarmed vehicles never alarmed), without a word."""
    client = redis.Redis.from_url(redis_url)
    old = worker_of(settings_of(redis_url, artifacts), "w-old")
    old.run_once()
    assert old.owned == {0, 1, 2, 3}
    new = worker_of(settings_of(redis_url, artifacts, detector="mcusum"), "w-new")
    with pytest.raises(DeploymentConflict, match=r"worker w-old \(alive, joined first\) runs another "
                                                 r"configuration \(.*HVWATCH_DETECTOR 'mcusum' here, "
                                                 r"'cusum' there"):
        new.run_once()
    new.shutdown()
    assert not new.owned and client.hkeys(keys.WORKER_CONFIGS) == [b"w-old"]
    old.rebalance()
    assert old.owned == {0, 1, 2, 3}  # the first keeps everything
    same = worker_of(settings_of(redis_url, artifacts), "w-same")  # one configuration: they share
    same.run_once()
    old.rebalance()  # gives w-same's share up
    same.rebalance()  # which it then takes
    assert sorted(old.owned | same.owned) == [0, 1, 2, 3] and not old.owned & same.owned
    # the old workers stopped: the new configuration starts
    old.shutdown()
    same.shutdown()
    new = worker_of(settings_of(redis_url, artifacts, detector="mcusum"), "w-new")
    new.run_once()
    assert new.owned == {0, 1, 2, 3}
    new.shutdown()


@pytest.mark.parametrize("change", [{"alpha": 0.01}, {"fusion_gate_m": 0.0}, {"alarm_episode_gap_s": 60.0},
                                    {"target_forget_steps": 20}, {"due_grace_ms": 100}])
def test_every_setting_that_changes_the_alarms_is_in_the_configuration(redis_url: str, artifacts: Path,
                                                                       change: dict) -> None:
    """A review: alpha (the threshold is not in the detector's identity), the fusion gate, the alarm
    episode gap and the forget window could differ between two workers, workers_agree true."""
    old = worker_of(settings_of(redis_url, artifacts), "w-old")
    old.run_once()
    new = worker_of(settings_of(redis_url, artifacts, **change), "w-new")
    (name,) = change
    with pytest.raises(DeploymentConflict, match=f"HVWATCH_{name.upper()} "):
        new.run_once()
    old.shutdown()


def test_a_worker_back_from_a_pause_joins_after_those_that_ran_meanwhile(redis_url: str,
                                                                         artifacts: Path) -> None:
    """A review: a cusum worker SIGSTOPped while an mcusum one started alone, then resumed, made the
    running one stop (it had joined first, once). Its heartbeats stopped longer than its lease while
    Redis answered: it joins anew, and stops."""
    old = worker_of(settings_of(redis_url, artifacts, lease_ttl_ms=300), "w-old")
    old.run_once()
    time.sleep(0.5)  # paused: its heartbeat and leases lapse
    new = worker_of(settings_of(redis_url, artifacts, lease_ttl_ms=300, detector="mcusum"), "w-new")
    new.run_once()
    assert new.owned == {0, 1, 2, 3}
    with pytest.raises(DeploymentConflict, match=r"worker w-new \(alive, joined first\)"):
        old.rebalance()
    new.rebalance()
    assert new.owned == {0, 1, 2, 3}
    new.shutdown()


def test_a_worker_cut_off_by_a_redis_restart_keeps_its_place(tmp_path: Path, artifacts: Path) -> None:
    """A review: after a Redis restart a crash-looping refused worker reconnected first (the right one
    backs off up to 5 s), joined first, and the right one stopped. Cut off by an outage, a worker keeps
    its place: the refused one may run until it is back, then yields."""
    proc, port = start_redis_server(tmp_path)
    url = f"redis://127.0.0.1:{port}/0"
    try:
        right = worker_of(settings_of(url, artifacts, lease_ttl_ms=300), "w-right")
        right.run_round()
        proc.terminate()
        proc.wait(10)
        assert right.run_round() > 0  # Redis away: it waits
        time.sleep(0.5)  # longer than its lease
        proc, _ = start_redis_server(tmp_path, port=port)
        wrong = worker_of(settings_of(url, artifacts, lease_ttl_ms=300, alpha=0.01), "w-wrong")
        wrong.run_once()  # reconnected first: nobody else alive
        deadline = time.monotonic() + 20
        while right.run_round() > 0 or right.away_since is not None:  # back
            assert time.monotonic() < deadline
        with pytest.raises(DeploymentConflict, match=r"worker w-right \(alive, joined first\)"):
            wrong.rebalance()
        wrong.shutdown()
        right.rebalance()
        assert right.owned == {0, 1, 2, 3}
        right.shutdown()
    finally:
        proc.terminate()
        proc.wait(10)


class _Proxy:
    """A TCP relay to a Redis that can be cut: one worker's link fails while Redis runs on."""

    def __init__(self, port: int) -> None:
        import socket
        import threading

        self.target, self.cut = port, threading.Event()
        self.server = socket.create_server(("127.0.0.1", 0))
        self.port = self.server.getsockname()[1]
        self.links: list = []
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        import socket
        import threading

        while True:
            try:
                near, _ = self.server.accept()
            except OSError:
                return
            if self.cut.is_set():
                near.close()
                continue
            far = socket.create_connection(("127.0.0.1", self.target))
            self.links += [near, far]
            for a, b in ((near, far), (far, near)):
                threading.Thread(target=self._pipe, args=(a, b), daemon=True).start()

    @staticmethod
    def _pipe(a, b) -> None:
        try:
            while data := a.recv(65536):
                b.sendall(data)
        except OSError:
            pass
        for end in (a, b):
            end.close()

    def sever(self) -> None:
        self.cut.set()
        for link in self.links:
            link.close()

    def mend(self) -> None:
        self.cut.clear()


def test_a_worker_cut_off_alone_comes_back_in_force(redis_url: str, artifacts: Path) -> None:
    """Cut off from Redis while Redis runs on (a network partition), it keeps its place as through a
    Redis restart: a configuration started meanwhile beside a worker never stopped yields to it when
    it is back. (The price of the rule that a configuration once refused never comes into force while
    a worker of the one in force lives, which a Redis hang with a crash-looping refused worker broke:
    the right worker came back second and stopped.)"""
    port = int(redis_url.rsplit(":", 1)[1].split("/")[0])
    proxy = _Proxy(port)
    old = worker_of(settings_of(f"redis://127.0.0.1:{proxy.port}/0", artifacts, lease_ttl_ms=300,
                                redis_timeout_s=2.0), "w-old")
    old.run_round()
    proxy.sever()
    assert old.run_round() > 0  # Redis away for it
    time.sleep(0.5)
    new = worker_of(settings_of(redis_url, artifacts, lease_ttl_ms=300, detector="mcusum"), "w-new")
    new.run_once()
    assert new.owned == {0, 1, 2, 3}
    proxy.mend()
    deadline = time.monotonic() + 20
    while old.run_round() > 0 or old.away_since is not None:  # back, in force
        assert time.monotonic() < deadline
    with pytest.raises(DeploymentConflict, match=r"worker w-old \(alive, joined first\)"):
        new.rebalance()
    new.shutdown()
    old.rebalance()
    old.rebalance()
    assert old.owned == {0, 1, 2, 3}
    old.shutdown()


def test_a_dead_worker_of_a_shorter_lease_is_not_counted_alive(redis_url: str, artifacts: Path) -> None:
    """A review: a worker SIGKILLed with a 3 s lease, replaced by one with a 60 s lease: the new one
    counted the dead one alive by its own lease (half the partitions left to it, unowned), then,
    its configuration pruned at 10 of its leases, stopped on "an older version"."""
    dead = worker_of(settings_of(redis_url, artifacts, lease_ttl_ms=300), "w-dead")
    dead.run_once()  # then killed: no shutdown
    time.sleep(0.4)
    new = worker_of(settings_of(redis_url, artifacts, lease_ttl_ms=60_000), "w-new")
    new.run_once()
    assert new.owned == {0, 1, 2, 3}
    time.sleep(3.1)  # past 10 of the dead one's leases (its configuration stays beside its heartbeat)
    for _ in range(2):
        new.rebalance()
    assert new.owned == {0, 1, 2, 3}
    new.shutdown()


def test_a_worker_beside_one_of_an_older_version_refuses_to_start(redis_url: str, artifacts: Path) -> None:
    """A review: a worker of bc48b95 (heartbeat, no configuration) beside a new one of another detector
    and alpha: both ran, nothing said. The older version's heartbeat is all it writes."""
    client = redis.Redis.from_url(redis_url)
    client.zadd(keys.WORKERS, {"w-older": int(time.time() * 1000)})
    new = worker_of(settings_of(redis_url, artifacts), "w-new")
    with pytest.raises(DeploymentConflict, match=r"worker w-older \(alive\) publishes no configuration"):
        new.run_once()
    assert not new.owned


def _api_calls(settings: Settings, *calls: tuple[str, str, dict | None]) -> list[httpx.Response]:
    async def go() -> list[httpx.Response]:
        out = []
        async with api_client(settings) as (_app, http):
            for method, path, body in calls:
                token = "cav" if path.startswith("/v1/shares") else "sub"
                out.append(await http.request(method, path, json=body,
                                              headers={"authorization": f"Bearer {token}"}))
        return out

    return asyncio.run(go())


def _message(seq: int) -> dict:
    return {"cav_id": "cav-1", "seq": seq, "t": 1_765_600_000.0 + seq / 10,
            "own": {"lat": 41.8077, "lon": -72.2540},
            "sensed": [{"object_id": "o5", "lat": 41.8079, "lon": -72.2538}]}


def test_the_api_refuses_shares_of_another_layout_than_the_workers_with_503(redis_url: str,
                                                                            artifacts: Path) -> None:
    """Before: an API at 0.005-degree tiles beside a worker at 0.05 stopped all monitoring."""
    client = redis.Redis.from_url(redis_url)
    worker = worker_of(settings_of(redis_url, artifacts), "w-1")
    worker.run_once()
    before = set(client.keys("*"))
    share, ready, status = _api_calls(settings_of(redis_url, artifacts, region_deg=0.005),
                                      ("POST", "/v1/shares", _message(1)), ("GET", "/readyz", None),
                                      ("GET", "/v1/status", None))
    assert share.status_code == 503 and share.headers["retry-after"] == "10"
    assert "HVWATCH_REGION_DEG 0.005 here, 0.05 in worker w-1" in share.json()["detail"]
    assert set(client.keys("*")) == before  # nothing of it was written
    assert ready.status_code == 503 and "HVWATCH_REGION_DEG" in ready.json()["detail"]
    assert ready.json()["redis"] is True  # Redis itself is fine
    assert "HVWATCH_REGION_DEG 0.005 here" in status.json()["layout_conflict"]
    # a flushed (or restarted) Redis: the workers decide again at their next heartbeat, and a refused
    # API can never take the deployment over (a review: it claimed the empty Redis, the worker stopped)
    client.flushall()
    worker.rebalance()
    (share,) = _api_calls(settings_of(redis_url, artifacts, region_deg=0.005),
                          ("POST", "/v1/shares", _message(2)))
    assert share.status_code == 503
    worker.shutdown()


def test_a_worker_skips_the_due_entries_an_api_of_another_layout_wrote(
        redis_url: str, artifacts: Path, capsys: pytest.CaptureFixture) -> None:
    """With no worker alive the API accepts (nothing reads its keys yet); a worker of another layout
    that starts then must not read those region names as its own tiles."""
    client = redis.Redis.from_url(redis_url)
    (share,) = _api_calls(settings_of(redis_url, artifacts, region_deg=0.005),
                          ("POST", "/v1/shares", _message(1)))
    assert share.status_code == 202
    worker = worker_of(settings_of(redis_url, artifacts), "w-1")
    for _ in range(3):
        worker.run_once()
    assert not worker.buffer and not client.keys("hv:*:state:*")  # nothing of it processed
    worker.stats.flush(client)
    assert float(client.hget(keys.STATS, "foreign_layout_entries")) == 1.0  # the one region step
    streams = [keys.due_stream(p) for p in range(4) if client.exists(keys.due_stream(p))]
    groups = [g for stream in streams for g in client.xinfo_groups(stream)]
    assert groups and sum(g["pending"] + (g.get("lag") or 0) for g in groups) == 0
    # (acknowledged: not read again, not counted in the workers' lag)
    assert capsys.readouterr().err.count("skipping due entries written under layout 0.005/4") == 1
    worker.shutdown()


def test_a_graph_copied_over_the_served_one_is_refused_at_start(tmp_path: Path) -> None:
    """Before: urban-meatp.h1.onnx copied over highway-meatp.h1.onnx was loaded without a word, and its
    statistics summed on under the old model's calibration."""
    import shutil

    from models.runtime import ModelFileError
    from services.paths import ARTIFACTS_DIR

    for path in ARTIFACTS_DIR.glob("highway-meatp.*"):
        shutil.copy(path, tmp_path / path.name)
    settings = Settings(predictor="meatp", artifacts_dir=tmp_path)
    assert load_models(settings)[0].path.name == "highway-meatp.h1.onnx"  # the shipped files load
    shutil.copy(ARTIFACTS_DIR / "urban-meatp.h1.onnx", tmp_path / "highway-meatp.h1.onnx")
    with pytest.raises(ModelFileError, match="highway-meatp.h1.onnx: sha256 differs from its model card"):
        load_models(settings)


def test_a_refused_api_stays_refused_while_no_worker_is_alive(redis_url: str, artifacts: Path,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    """A review: a refused API accepted shares (202) for the seconds after a FLUSHALL or a Redis
    restart that emptied the heartbeats, which the workers then skipped as another layout's: lost
    without a sign. And an API with a shorter HVWATCH_LEASE_TTL_MS (200 ms) saw no worker alive
    between heartbeats (1 s apart) and let 10 of 12 shares of another layout through."""
    import services.deployment

    monkeypatch.setattr(services.deployment, "CHECK_EVERY_S", 0.0)  # a read at every request
    client = redis.Redis.from_url(redis_url)
    worker = worker_of(settings_of(redis_url, artifacts), "w-1")
    worker.run_once()
    api_settings = settings_of(redis_url, artifacts, region_deg=0.005, lease_ttl_ms=200)

    async def go() -> list[int]:
        codes = []
        async with api_client(api_settings, "cav") as (_app, http):
            async def share(seq: int) -> int:
                return (await http.post("/v1/shares", json=_message(seq))).status_code

            await asyncio.sleep(0.5)  # the worker's heartbeat is older than the API's own lease
            codes.append(await share(1))
            client.flushall()  # no worker alive now
            codes.append(await share(2))
            # the workers come back with this API's layout (restarted with it): accepted again
            right = worker_of(settings_of(redis_url, artifacts, region_deg=0.005), "w-2")
            right.run_once()
            codes.append(await share(3))
            right.shutdown()
        return codes

    assert asyncio.run(go()) == [503, 503, 202]
    worker.shutdown()
