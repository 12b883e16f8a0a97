"""Shared fixtures. Redis is always a real `redis-server`, started on a free port for the session."""

from __future__ import annotations

import signal
import time
from collections.abc import Iterator

import pytest
from redis_servers import flush, serve_all_slots, start_redis_server


def _default_stop_signals() -> None:
    """Start from the default dispositions of the stop signals, whatever the runner inherited.

    The commands keep a signal their caller ignores ignored (nohup ignores SIGHUP, a background job
    of a non-interactive shell SIGINT), as they should; the tests that send those signals to them,
    or to themselves, would then test nothing but that. An ignored disposition is inherited by
    every child, so it is reset here, once, in the test process."""
    defaults = {signal.SIGINT: signal.default_int_handler, signal.SIGTERM: signal.SIG_DFL,
                signal.SIGHUP: signal.SIG_DFL}
    for sig, handler in defaults.items():
        if signal.getsignal(sig) is signal.SIG_IGN:
            signal.signal(sig, handler)


_default_stop_signals()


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
    proc, port = start_redis_server(tmp_path_factory.mktemp("redis-cluster"), cluster=True)
    try:
        serve_all_slots(port)
        yield f"redis://127.0.0.1:{port}/0"
    finally:
        proc.terminate()
        proc.wait(timeout=10)


@pytest.fixture(scope="session")
def redis_cluster3_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A private three-node Redis Cluster (a third of the slots on each node, no replicas) for this
    test session; yields the URL of its first node (a cluster client finds the others from it)."""
    import redis

    procs, clients = [], []
    try:
        for i in range(3):  # inside the try: a node that fails to start stops the ones started
            workdir = tmp_path_factory.mktemp(f"redis-cluster3-{i}")
            proc, port = start_redis_server(workdir, cluster=True)
            procs.append(proc)
            clients.append(redis.Redis(port=port))
        bounds = [0, 5461, 10923, 16384]
        for i, client in enumerate(clients):
            client.execute_command("CLUSTER", "ADDSLOTSRANGE", bounds[i], bounds[i + 1] - 1)
        first_port = clients[0].connection_pool.connection_kwargs["port"]
        for client in clients[1:]:
            client.execute_command("CLUSTER", "MEET", "127.0.0.1", first_port)
        deadline = time.monotonic() + 20

        def ready(client: redis.Redis) -> bool:
            info = client.cluster("info")
            return info["cluster_state"] == "ok" and int(info["cluster_known_nodes"]) == 3

        while not all(ready(c) for c in clients):
            if time.monotonic() > deadline:
                pytest.fail("the three-node Redis Cluster did not become ready")
            time.sleep(0.1)
        yield f"redis://127.0.0.1:{first_port}/0"
    finally:
        for client in clients:
            client.close()
        for proc in procs:
            proc.terminate()
            proc.wait(timeout=10)


@pytest.fixture()
def redis_cluster3_url(redis_cluster3_server: str) -> Iterator[str]:
    """The session's three-node Redis Cluster, flushed (every node) before each test."""
    flush(redis_cluster3_server, cluster=True)
    yield redis_cluster3_server


@pytest.fixture()
def redis_cluster_url(redis_cluster_server: str) -> Iterator[str]:
    """The session's one-node Redis Cluster, flushed before each test."""
    flush(redis_cluster_server)
    yield redis_cluster_server


@pytest.fixture()
def redis_url(redis_server: str) -> Iterator[str]:
    """The session's Redis, flushed before each test so tests never share state."""
    flush(redis_server)
    yield redis_server
