"""Helpers for the API tests: a real uvicorn server in a thread on a free port, over a real Redis."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import httpx
import redis
import uvicorn
from redis_servers import free_port

from api.app import create_app
from services import keys
from services.paths import ARTIFACTS_DIR
from services.settings import Settings

CAV_TOKEN = "test-cav-token"
SUB_TOKEN = "test-sub-token"


def shipped_predictor() -> str:
    """The learnt predictor the service ships with (MEATP) once its artifacts are in the tree."""
    ready = (ARTIFACTS_DIR / "highway-meatp.h1.onnx").is_file() and (
        ARTIFACTS_DIR / "highway-meatp.detector.json"
    ).is_file()
    return "meatp" if ready else "cv"


def service_settings(redis_url: str, **extra) -> Settings:
    base = {
        "redis_url": redis_url,
        "cav_tokens": (CAV_TOKEN,),
        "subscriber_tokens": (SUB_TOKEN,),
        "predictor": shipped_predictor(),
        "artifacts_dir": ARTIFACTS_DIR,
        "partitions": 4,
        "due_grace_ms": 20,
    }
    return Settings(**(base | extra))


@dataclass
class LiveApi:
    url: str
    settings: Settings

    @property
    def ws_url(self) -> str:
        return "ws://" + self.url[len("http://") :]

    def client(self, token: str | None = CAV_TOKEN) -> httpx.Client:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        return httpx.Client(base_url=self.url, headers=headers, timeout=30)


def start_api(settings: Settings) -> tuple[uvicorn.Server, threading.Thread, str]:
    port = free_port()
    server = uvicorn.Server(
        uvicorn.Config(
            create_app(settings),
            host="127.0.0.1",
            port=port,
            log_level="warning",
            lifespan="on",
            ws="websockets-sansio",
        )
    )
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        if time.monotonic() > deadline or not thread.is_alive():
            raise RuntimeError("uvicorn did not start")
        time.sleep(0.02)
    return server, thread, f"http://127.0.0.1:{port}"


def publish(redis_url: str, n: int, target: str = "t1", lon: float = -72.25, lat: float = 41.8) -> list[str]:
    """XADD n alarms the way the worker's commit script does (fields of api.schemas.Alarm)."""
    client = redis.Redis.from_url(redis_url)
    pipe = client.pipeline(transaction=False)
    now_ms = int(time.time() * 1000)
    for i in range(n):
        pipe.xadd(
            keys.ALARMS,
            {
                "target_id": target,
                "step": 17656000000 + i,
                "t": 1765600000.0 + i / 10,
                "lat": lat,
                "lon": lon,
                "statistic": 7.5,
                "threshold": 6.9,
                "detector": "cusum",
                "predictor": "cv",
                "region": "836_-1446",
                "obs_ms": now_ms,
                "emitted_ms": now_ms,
            },
        )
    return [i.decode() for i in pipe.execute()]
