"""Shared fixtures. Redis is always a real `redis-server`, started on a free port for the session."""

from __future__ import annotations

import shutil
import socket
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_redis_server(workdir: Path, *extra: str) -> tuple[subprocess.Popen[bytes], int]:
    exe = shutil.which("redis-server")
    if exe is None:
        pytest.fail("redis-server is not installed (make test installs it with apt)")
    port = free_port()
    proc = subprocess.Popen(
        [exe, "--port", str(port), "--bind", "127.0.0.1", "--save", "", "--appendonly", "no",
         "--dir", str(workdir), *extra],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return proc, port
        except OSError:
            time.sleep(0.05)
    proc.kill()
    pytest.fail("redis-server did not start")


@pytest.fixture(scope="session")
def redis_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A private redis-server for this test session; yields its URL."""
    proc, port = start_redis_server(tmp_path_factory.mktemp("redis"))
    yield f"redis://127.0.0.1:{port}/0"
    proc.terminate()
    proc.wait(timeout=10)


@pytest.fixture(scope="session")
def redis_cluster_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A private one-node Redis Cluster (every slot on it) for this test session; yields its URL.

    It refuses any request whose keys lie in two slots (CROSSSLOT), as a many-node cluster does.
    """
    import redis

    workdir = tmp_path_factory.mktemp("redis-cluster")
    proc, port = start_redis_server(
        workdir, "--cluster-enabled", "yes", "--cluster-config-file", str(workdir / "nodes.conf")
    )
    client = redis.Redis(port=port)
    client.execute_command("CLUSTER", "ADDSLOTSRANGE", 0, 16383)
    deadline = time.monotonic() + 10
    while client.cluster("info")["cluster_state"] != "ok":
        if time.monotonic() > deadline:
            proc.kill()
            pytest.fail("the one-node Redis Cluster did not become ready")
        time.sleep(0.05)
    client.close()
    yield f"redis://127.0.0.1:{port}/0"
    proc.terminate()
    proc.wait(timeout=10)


@pytest.fixture()
def redis_cluster_url(redis_cluster_server: str) -> Iterator[str]:
    """The session's one-node Redis Cluster, flushed before each test."""
    import redis

    client = redis.Redis.from_url(redis_cluster_server)
    client.flushall()
    client.close()
    yield redis_cluster_server


@pytest.fixture()
def redis_url(redis_server: str) -> Iterator[str]:
    """The session's Redis, flushed before each test so tests never share state."""
    import redis

    client = redis.Redis.from_url(redis_server)
    client.flushall()
    client.close()
    yield redis_server
