"""Fixtures of the API tests: a real uvicorn server over a real Redis, and a worker thread."""

from __future__ import annotations

import threading
from collections.abc import Iterator

import pytest
from service_live import LiveApi, service_settings, start_api

from services.settings import Settings


@pytest.fixture()
def api_settings(redis_url: str) -> Settings:
    return service_settings(redis_url)


@pytest.fixture()
def live_api(api_settings: Settings) -> Iterator[LiveApi]:
    server, thread, url = start_api(api_settings)
    yield LiveApi(url, api_settings)
    server.should_exit = True
    thread.join(timeout=10)


@pytest.fixture()
def worker_thread(api_settings: Settings) -> Iterator[object]:
    from services.worker import Worker

    worker = Worker(api_settings, "test-worker")
    thread = threading.Thread(target=worker.run, daemon=True)
    thread.start()
    yield worker
    worker.stop_event.set()
    thread.join(timeout=10)
