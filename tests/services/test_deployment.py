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

from api.app import create_app
from services import keys
from services.deployment import (
    LAYOUT_FRESH_MS,
    DeploymentConflict,
    LayoutClaim,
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


def test_a_layout_conflict_names_each_setting_that_differs() -> None:
    mine = json.dumps({"partitions": 16, "region_deg": 0.005}, sort_keys=True)
    held = json.dumps({"partitions": 16, "region_deg": 0.05}, sort_keys=True)
    reason = layout_conflict(mine, held)
    assert "HVWATCH_REGION_DEG 0.005 here, 0.05 in Redis" in reason
    assert "HVWATCH_PARTITIONS" in reason.split("):")[1] and "PARTITIONS 16 here" not in reason
    assert f"{LAYOUT_FRESH_MS / 1000:g} s after the last process of the old one stopped" in reason


def test_of_two_configurations_the_worker_that_joined_later_yields() -> None:
    old = {"detector": "cusum", "alpha": 0.001, "joined_ms": 1_000}
    new = {"detector": "mcusum", "alpha": 0.001, "joined_ms": 2_000}
    configs = {"w-old": old, "w-new": new}
    alive = ["w-new", "w-old"]
    reason = config_conflict("w-new", new, configs, alive)
    assert reason is not None and "worker w-old (alive)" in reason
    assert "detector 'mcusum' here, 'cusum' there" in reason and "alpha" not in reason
    assert config_conflict("w-old", old, configs, alive) is None  # the first stays
    # joined in the same ms: by name, so exactly one of the two yields
    tie = {"w-a": {**old, "joined_ms": 5}, "w-b": {**new, "joined_ms": 5}}
    assert config_conflict("w-a", tie["w-a"], tie, ["w-a", "w-b"]) is None
    assert config_conflict("w-b", tie["w-b"], tie, ["w-a", "w-b"]) is not None
    # a dead worker's configuration, and one equal to ours but for its joining time, do not count
    assert config_conflict("w-new", new, configs, ["w-new"]) is None
    assert config_differences({**old, "joined_ms": 9}, old) == []


# ----------------------------------------------------------------------------- against Redis


def test_the_first_layout_claims_redis_and_another_is_refused_until_it_lapses(redis_url: str,
                                                                               artifacts: Path) -> None:
    client = redis.Redis.from_url(redis_url)
    first = LayoutClaim(client, settings_of(redis_url, artifacts))
    assert first.refresh() == "claimed"
    assert first.refresh() == "held"
    assert 0 < client.pttl(keys.LAYOUT) <= LAYOUT_FRESH_MS
    other = LayoutClaim(client, settings_of(redis_url, artifacts, region_deg=0.005))
    with pytest.raises(DeploymentConflict, match="HVWATCH_REGION_DEG 0.005 here, 0.05 in Redis"):
        other.refresh()
    assert client.get(keys.LAYOUT).decode() == first.layout  # the refusal wrote nothing
    client.pexpire(keys.LAYOUT, 1)  # as when the old layout's last process stopped LAYOUT_FRESH_MS ago
    time.sleep(0.01)
    assert other.refresh() == "claimed"
    with pytest.raises(DeploymentConflict, match="HVWATCH_REGION_DEG 0.05 here, 0.005 in Redis"):
        first.refresh()


def test_a_worker_of_another_layout_refuses_to_start_and_takes_nothing(redis_url: str,
                                                                       artifacts: Path) -> None:
    """Before: an API at 0.005-degree tiles and a worker at 0.05 committed empty steps for ever."""
    client = redis.Redis.from_url(redis_url)
    LayoutClaim(client, settings_of(redis_url, artifacts, region_deg=0.005)).refresh()  # e.g. the API's
    worker = worker_of(settings_of(redis_url, artifacts), "w-1")
    with pytest.raises(DeploymentConflict, match="HVWATCH_REGION_DEG 0.05 here, 0.005 in Redis"):
        worker.run_once()
    assert not worker.owned and not any(client.exists(keys.lease(p)) for p in range(4))


def test_a_worker_of_another_configuration_refuses_to_start_beside_a_live_one(redis_url: str,
                                                                              artifacts: Path) -> None:
    """Before: a cusum and an mcusum worker reset each other's statistics at every hand-over (515
    restarts in 90 s, 14 of 102 alarmed vehicles never alarmed), without a word."""
    client = redis.Redis.from_url(redis_url)
    old = worker_of(settings_of(redis_url, artifacts), "w-old")
    old.run_once()
    assert old.owned == {0, 1, 2, 3}
    new = worker_of(settings_of(redis_url, artifacts, detector="mcusum"), "w-new")
    with pytest.raises(DeploymentConflict, match=r"worker w-old \(alive\) runs another configuration "
                                                 r"\(.*detector 'mcusum' here, 'cusum' there"):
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


def test_a_different_alpha_is_another_configuration(redis_url: str, artifacts: Path) -> None:
    """The threshold is not in the detector's identity (its statistic stays valid), but two workers
    alarming at two thresholds make the alarms depend on which worker holds the region."""
    old = worker_of(settings_of(redis_url, artifacts), "w-old")
    old.run_once()
    new = worker_of(settings_of(redis_url, artifacts, alpha=0.01), "w-new")
    with pytest.raises(DeploymentConflict, match="alpha 0.01 here, 0.001 there"):
        new.run_once()
    old.shutdown()


def test_the_api_refuses_shares_of_another_layout_with_503_and_is_not_ready(redis_url: str,
                                                                            artifacts: Path) -> None:
    client = redis.Redis.from_url(redis_url)
    LayoutClaim(client, settings_of(redis_url, artifacts)).refresh()  # the workers' 0.05-degree tiles
    settings = settings_of(redis_url, artifacts, region_deg=0.005)
    message = {"cav_id": "cav-1", "seq": 1, "t": 1_765_600_000.0,
               "own": {"lat": 41.8077, "lon": -72.2540},
               "sensed": [{"object_id": "o5", "lat": 41.8079, "lon": -72.2538}]}

    async def go() -> tuple[httpx.Response, httpx.Response, httpx.Response]:
        app = create_app(settings)
        async with app.router.lifespan_context(app):
            transport = httpx.ASGITransport(app=app)
            async with httpx.AsyncClient(transport=transport, base_url="http://api") as http:
                share = await http.post("/v1/shares", json=message, headers={"authorization": "Bearer cav"})
                ready = await http.get("/readyz")
                status = await http.get("/v1/status", headers={"authorization": "Bearer sub"})
        return share, ready, status

    share, ready, status = asyncio.run(go())
    assert share.status_code == 503 and share.headers["retry-after"] == "10"
    assert "HVWATCH_REGION_DEG 0.005 here, 0.05 in Redis" in share.json()["detail"]
    assert not [k for k in client.keys("*") if k != keys.LAYOUT.encode()]  # nothing of it was written
    assert ready.status_code == 503 and "HVWATCH_REGION_DEG" in ready.json()["detail"]
    assert ready.json()["redis"] is True  # Redis itself is fine
    assert "HVWATCH_REGION_DEG 0.005 here" in status.json()["layout_conflict"]


def test_the_status_serves_what_the_live_workers_run(redis_url: str, artifacts: Path) -> None:
    """Before: the API's own settings (meatp, cusum, 3.5 m) whatever the workers ran."""
    worker = worker_of(settings_of(redis_url, artifacts, detector="glrt", lane_width_m=3.0), "w-1")
    worker.run_once()
    settings = settings_of(redis_url, artifacts)

    async def go() -> dict:
        app = create_app(settings)
        async with app.router.lifespan_context(app):
            transport = httpx.ASGITransport(app=app)
            async with httpx.AsyncClient(transport=transport, base_url="http://api") as http:
                return (await http.get("/v1/status", headers={"authorization": "Bearer sub"})).json()

    status = asyncio.run(go())
    worker.shutdown()
    assert status["serving"]["detector"] == "glrt" and status["serving"]["lane_width_m"] == 3.0
    (config,) = status["workers"]
    assert config["name"] == "w-1" and config["predictor"] == "cv" and config["predictor_sha256"] is None
    assert status["workers_agree"] is True and status["layout_conflict"] is None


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
