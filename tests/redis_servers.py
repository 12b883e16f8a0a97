"""Private `redis-server` processes for the tests: plain, or a Redis Cluster node."""

from __future__ import annotations

import random
import shutil
import socket
import subprocess
import time
from pathlib import Path

import pytest


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_cluster_port() -> int:
    """A free port whose cluster-bus port (port + 10000, Redis Cluster's node-to-node link) is free too."""
    for _ in range(100):
        port = random.randint(20_000, 55_000)
        try:
            for p in (port, port + 10_000):
                with socket.socket() as s:
                    s.bind(("127.0.0.1", p))
        except OSError:
            continue
        return port
    pytest.fail("no free port pair for a Redis Cluster node")


def start_redis_server(
    workdir: Path, *extra: str, cluster: bool = False, port: int | None = None
) -> tuple[subprocess.Popen[bytes], int]:
    exe = shutil.which("redis-server")
    if exe is None:
        pytest.fail("redis-server is not installed (make test installs it with apt)")
    if port is None:  # a given one: a server restarted where its clients expect it
        port = free_cluster_port() if cluster else free_port()
    if cluster:
        extra = ("--cluster-enabled", "yes", "--cluster-config-file", str(workdir / "nodes.conf"), *extra)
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


def serve_all_slots(port: int, timeout_s: float = 10.0) -> None:
    """Make the cluster-mode server on `port` a one-node cluster: every slot on it, state ok."""
    import redis

    client = redis.Redis(port=port)
    try:
        client.execute_command("CLUSTER", "ADDSLOTSRANGE", 0, 16383)
        deadline = time.monotonic() + timeout_s
        while client.cluster("info")["cluster_state"] != "ok":
            if time.monotonic() > deadline:
                pytest.fail("the one-node Redis Cluster did not become ready")
            time.sleep(0.05)
    finally:
        client.close()


def flush(url: str, cluster: bool = False) -> None:
    """Empty a test server (every node of a cluster)."""
    import redis
    from redis.cluster import RedisCluster

    client = RedisCluster.from_url(url) if cluster else redis.Redis.from_url(url)
    client.flushall()
    client.close()
