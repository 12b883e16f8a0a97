"""`hvwatch up` (its own redis-server, the API, N workers; Ctrl-C stops all) and the compose file."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
import yaml
from processes import alive, wait_gone
from redis_servers import free_port

from loadtest.bench_e2e import process_tree
from services.paths import REPO_ROOT


def descendants(pid: int) -> set[int]:
    """Every live process below `pid` (from /proc)."""
    return set(process_tree(pid)) - {pid}


@pytest.mark.slow
def test_up_runs_everything_and_ctrl_c_stops_it_all(tmp_path: Path) -> None:
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("HVWATCH_")}
    env.update(
        {"HVWATCH_CAV_TOKENS": "up-cav", "HVWATCH_SUBSCRIBER_TOKENS": "up-sub", "HVWATCH_PREDICTOR": "cv"}
    )
    log = (tmp_path / "up.log").open("w")
    up = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "up", "--port", str(port), "--workers", "2"],
        cwd=REPO_ROOT,
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    try:
        url = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            try:
                if httpx.get(f"{url}/readyz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert up.poll() is None, (tmp_path / "up.log").read_text()
            time.sleep(0.2)
        else:
            raise AssertionError("hvwatch up did not become ready")
        text = (tmp_path / "up.log").read_text()
        # its own Redis listens on a unix socket in a 0700 folder only, no TCP port: no other local
        # user can read the positions
        (line,) = [ln for ln in text.splitlines() if "started redis-server at" in ln]
        sock = Path(line.split("unix://", 1)[1].split("?", 1)[0])
        assert sock.is_socket() and (sock.parent.stat().st_mode & 0o077) == 0
        body = {
            "cav_id": "cav-1",
            "seq": 1,
            "t": round(time.time(), 1),
            "own": {"lat": 41.8, "lon": -72.25},
            "sensed": [],
        }
        r = httpx.post(f"{url}/v1/shares", json=body, headers={"Authorization": "Bearer up-cav"})
        assert r.status_code == 202
        kids = descendants(up.pid)
        commands = [Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode() for pid in kids]
        assert sum("redis-server" in c for c in commands) == 1
        assert sum(" api " in c for c in commands) == 1
        assert sum(" worker " in c for c in commands) == 2
        metrics = httpx.get(f"{url}/metrics", timeout=5).text
        deadline = time.monotonic() + 10
        while "hvwatch_workers_alive 2.0" not in metrics and time.monotonic() < deadline:
            time.sleep(0.3)
            metrics = httpx.get(f"{url}/metrics", timeout=5).text
        assert "hvwatch_workers_alive 2.0" in metrics
        up.send_signal(signal.SIGINT)  # what Ctrl-C sends
        assert up.wait(timeout=30) == 0
        time.sleep(0.2)
        assert not [pid for pid in kids if alive(pid)], "children left running"
        with pytest.raises(httpx.HTTPError):
            httpx.get(f"{url}/healthz", timeout=1)
    finally:
        if up.poll() is None:
            up.kill()
            up.wait()
        for pid in descendants(up.pid):
            os.kill(pid, signal.SIGKILL)


def _start_up(tmp_path: Path, port: int, name: str) -> tuple[subprocess.Popen[bytes], Path]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("HVWATCH_")}
    env.update({"HVWATCH_CAV_TOKENS": "up-cav", "HVWATCH_SUBSCRIBER_TOKENS": "up-sub",
                "HVWATCH_PREDICTOR": "cv"})
    env["TMPDIR"] = str(_up_tmp(tmp_path))  # where `up` makes its folder
    log = tmp_path / f"{name}.log"
    up = subprocess.Popen([sys.executable, "-m", "services.cli", "up", "--port", str(port)], cwd=REPO_ROOT,
                          env=env, stdout=log.open("w"), stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 90
    while "Ctrl-C stops all" not in log.read_text():
        assert up.poll() is None and time.monotonic() < deadline, log.read_text()
        time.sleep(0.2)
    return up, log


def _up_tmp(tmp_path: Path) -> Path:
    folder = tmp_path / "tmp"
    folder.mkdir(exist_ok=True)
    return folder


def _gone(pids: set[int], timeout_s: float = 15.0) -> bool:
    return not wait_gone(pids, timeout_s)


@pytest.mark.slow
def test_up_stops_when_its_redis_dies_and_its_children_die_with_it(tmp_path: Path) -> None:
    """Found by an operability audit: `up` kept running (every request a 503) after its redis-server
    died, exiting 0 at Ctrl-C; a SIGKILLed `up` left its redis-server, API and worker running, and the
    next `up` on the port took the orphaned API's /healthz for its own."""
    port = free_port()
    up, log = _start_up(tmp_path, port, "first")
    kids = descendants(up.pid)
    try:
        redis_pid = next(pid for pid in kids if b"redis-server" in Path(f"/proc/{pid}/cmdline").read_bytes())
        os.kill(redis_pid, signal.SIGKILL)
        assert up.wait(timeout=30) == 1
        said = log.read_text()
        assert "redis-server exited with status" in said
        assert "redis-server: " in said and "ready to accept connections" in said  # its own log's tail
        assert _gone(kids), "children left running"
        assert list(_up_tmp(tmp_path).iterdir()) == []
        up, log = _start_up(tmp_path, port, "second")
        kids = descendants(up.pid)
        up.kill()  # SIGKILL: `up` cleans nothing up itself
        up.wait()
        assert _gone(kids), "a SIGKILLed up left its children running"
        (stale,) = _up_tmp(tmp_path).iterdir()  # its folder: the next `up` removes it
        up, log = _start_up(tmp_path, port, "third")
        kids = descendants(up.pid)
        assert stale not in list(_up_tmp(tmp_path).iterdir()) and len(list(_up_tmp(tmp_path).iterdir())) == 1
        up.send_signal(signal.SIGINT)
        assert up.wait(timeout=30) == 0 and _gone(kids)
        assert list(_up_tmp(tmp_path).iterdir()) == []
        with socket.socket() as holder:  # someone else on the port: refused before anything starts
            holder.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # the killed API's TIME_WAITs
            holder.bind(("127.0.0.1", port))
            holder.listen()
            busy = subprocess.run([sys.executable, "-m", "services.cli", "up", "--port", str(port)],
                                  cwd=REPO_ROOT, capture_output=True, text=True, timeout=60)
        refused = f"--port {port}: cannot listen on 127.0.0.1:{port} (Address already in use)"
        assert busy.returncode == 2 and refused in busy.stderr, busy.stderr
    finally:
        if up.poll() is None:
            up.kill()
            up.wait()
        for pid in kids | descendants(up.pid):
            if alive(pid):
                os.kill(pid, signal.SIGKILL)


@pytest.mark.slow
def test_a_closed_terminal_stops_up_as_sigterm_does(tmp_path: Path) -> None:
    """SIGHUP (the terminal closed) killed `up` outright: its children died with it (the kernel's
    parent-death signal) but its folder was left for the next `up` to find stale. It now stops as
    on SIGTERM: children first, then the folder."""
    up, _log = _start_up(tmp_path, free_port(), "hup")
    kids = descendants(up.pid)
    try:
        up.send_signal(signal.SIGHUP)
        assert up.wait(timeout=30) == 0 and _gone(kids)
        assert list(_up_tmp(tmp_path).iterdir()) == []
    finally:
        if up.poll() is None:
            up.kill()
            up.wait()
        for pid in kids:
            if alive(pid):
                os.kill(pid, signal.SIGKILL)


def test_up_rejects_bad_arguments() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "services.cli", "up", "--workers", "0"],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2 and "argument --workers: must be at least 1, got" in out.stderr
    env = {k: v for k, v in os.environ.items() if not k.startswith("HVWATCH_")}
    out = subprocess.run(
        [sys.executable, "-m", "services.cli", "worker"],
        cwd=REPO_ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2 and "HVWATCH_REDIS_URL" in out.stderr
    out = subprocess.run(
        [sys.executable, "-m", "services.cli", "up"],
        cwd=REPO_ROOT,
        env=env | {"HVWATCH_REDIS_CLUSTER": "1"},
        capture_output=True,
        text=True,
        timeout=60,
    )
    # its own redis-server is no cluster: refused before anything starts
    assert out.returncode == 2 and "HVWATCH_REDIS_CLUSTER=1 needs HVWATCH_REDIS_URL" in out.stderr


def test_compose_file_structure() -> None:
    doc = yaml.safe_load((REPO_ROOT / "docker-compose.yml").read_text())
    services = doc["services"]
    assert set(services) >= {"redis", "api", "worker", "loadtest"}
    redis_cmd = " ".join(services["redis"]["command"])
    # nothing on disk: an AOF or RDB file keeps positions past their TTL (privacy by design)
    command = services["redis"]["command"]
    assert "--appendonly no" in redis_cmd and command[command.index("--save") + 1] == ""
    assert "volumes" not in services["redis"]
    # a cap, and the one policy the service can run on (an evicted guard or state breaks exactly-once)
    assert command[command.index("--maxmemory-policy") + 1] == "noeviction" and "--maxmemory" in command
    for name in ("redis", "api", "worker"):
        assert services[name]["healthcheck"]["test"][0] == "CMD", name
    assert "readyz" in " ".join(services["api"]["healthcheck"]["test"])
    worker = services["worker"]
    assert "container_name" not in worker and "ports" not in worker  # so --scale worker=N works
    assert worker["command"][:2] == ["hvwatch", "worker"]
    assert services["api"]["depends_on"]["redis"]["condition"] == "service_healthy"
    assert set(worker["depends_on"]) == {"redis"}  # nothing from the API
    for name in ("api", "worker"):
        env = services[name]["environment"]
        # the bundled Redis unless the environment names another (a cluster node)
        assert env["HVWATCH_REDIS_URL"] == "${HVWATCH_REDIS_URL:-redis://redis:6379/0}"
        assert env["HVWATCH_REDIS_CLUSTER"] == "${HVWATCH_REDIS_CLUSTER:-0}"
        assert {"HVWATCH_CAV_TOKENS", "HVWATCH_SUBSCRIBER_TOKENS", "HVWATCH_PREDICTOR"} <= set(env)
    assert services["loadtest"]["command"][:2] == ["hvwatch", "loadtest"]
    assert "http://api:8000" in services["loadtest"]["command"]
    assert services["loadtest"]["depends_on"]["api"]["condition"] == "service_healthy"
    assert worker["build"] == services["api"]["build"] and worker["image"] == services["api"]["image"]
    command = services["loadtest"]["command"]
    report_dir = command[command.index("--json") + 1].rsplit("/", 1)[0]
    assert services["loadtest"]["volumes"] == [f"loadtest-reports:{report_dir}"]  # the report outlives it
    assert set(doc["volumes"]) == {"loadtest-reports"}
    dockerfile = (REPO_ROOT / "Dockerfile").read_text()
    assert "FROM python:3.11" in dockerfile and "pip install" in dockerfile
    from services.settings import Settings

    known = {f"HVWATCH_{name.upper()}" for name in Settings.model_fields}
    assert set(services["api"]["environment"]) <= known  # every variable is a real setting


@pytest.mark.slow
def test_api_stops_with_status_0_on_sigterm(redis_url: str) -> None:
    """A stop asked for is a clean stop: `hvwatch api` exited 143 on SIGTERM (uvicorn re-raises the
    signal it caught), which systemd counts as a failure; the worker already exited 0."""
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("HVWATCH_")}
    env.update({"HVWATCH_REDIS_URL": redis_url, "HVWATCH_CAV_TOKENS": "api-cav",
                "HVWATCH_SUBSCRIBER_TOKENS": "api-sub", "HVWATCH_PREDICTOR": "cv"})
    api = subprocess.Popen([sys.executable, "-m", "services.cli", "api", "--port", str(port)], cwd=REPO_ROOT,
                           env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 60
        while True:
            assert api.poll() is None and time.monotonic() < deadline, api.stdout.read() if api.stdout else ""
            try:
                if httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=1.0).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.1)
        api.send_signal(signal.SIGTERM)
        assert api.wait(timeout=30) == 0
    finally:
        if api.poll() is None:
            api.kill()
            api.wait()


def test_only_the_folders_of_dead_ups_are_taken_for_stale(tmp_path: Path) -> None:
    """`remove_stale_workdirs` removes a folder only when its `up` is surely gone (the review found a
    version deleting every hvwatch-up-* folder would have passed the test above)."""
    from services.run import UP_PID_FILE, remove_stale_workdirs

    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True, check=True)
    dead_pid = gone.stdout.strip()  # a process that has exited

    def folder(name: str, pid: str | None) -> Path:
        path = tmp_path / f"hvwatch-up-{name}"
        path.mkdir()
        (path / "keep.txt").write_text("x")
        if pid is not None:
            (path / UP_PID_FILE).write_text(pid)
        return path

    dead = folder("dead", dead_pid)
    live = folder("live", str(os.getpid()))
    no_pid = folder("nopid", None)
    garbage = folder("garbage", "not a pid")
    answering = folder("answering", dead_pid)  # its pid is gone here, its redis still answers
    with socket.socket(socket.AF_UNIX) as server:
        server.bind(str(answering / "redis.sock"))
        server.listen()
        elsewhere = tmp_path / "elsewhere"
        elsewhere.mkdir()
        (elsewhere / UP_PID_FILE).write_text(dead_pid)
        link = tmp_path / "hvwatch-up-link"
        link.symlink_to(elsewhere)  # a link is never followed
        kept = [live, no_pid, garbage, answering, link, elsewhere / UP_PID_FILE]
        if os.getuid() == 0:  # only root can give a folder to another user
            other_user = folder("other", dead_pid)
            os.chown(other_user, 12345, 12345)
            kept.append(other_user)
        removed = remove_stale_workdirs(tmp_path)
    assert removed == [dead] and not dead.exists()
    for path in kept:
        assert path.exists(), path


def test_a_ctrl_c_while_the_api_starts_is_not_held_for_the_start_timeout() -> None:
    """`up` waited up to 60 s for the API's /healthz before it looked at a Ctrl-C (the review)."""
    from services.run import _wait_http

    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        asked = time.monotonic() + 0.3
        nobody = f"http://127.0.0.1:{free_port()}/healthz"
        assert _wait_http(nobody, sleeper, timeout_s=30, stopping=lambda: time.monotonic() > asked) is False
        assert sleeper.poll() is None  # it gave up at the stop, long before its 30 s (or the sleeper's)
    finally:
        sleeper.kill()
        sleeper.wait()


def _cli(argv: list[str], env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    """`hvwatch ARGV` as a real process: should a refusal regress, the timeout ends what it started."""
    return subprocess.run([sys.executable, "-m", "services.cli", *argv], cwd=REPO_ROOT, env=env,
                          capture_output=True, text=True, timeout=60)


def test_api_and_up_refuse_an_address_they_cannot_listen_on_naming_the_flag(tmp_path: Path) -> None:
    """`api` logged "serving" and then exited 3 inside uvicorn; `up` blamed --port for a bad --host."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("HVWATCH_")}
    env.update({"HVWATCH_REDIS_URL": "redis://127.0.0.1:1/0",  # nobody there: the API would wait
                "TMPDIR": str(_up_tmp(tmp_path))})
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        busy = holder.getsockname()[1]
        cases = [
            (["api", "--port", str(busy)], f"--port {busy}: cannot listen on 127.0.0.1:{busy} "
             "(Address already in use)"),
            (["up", "--port", str(busy)], f"--port {busy}: cannot listen on 127.0.0.1:{busy} "
             "(Address already in use)"),
            (["api", "--host", "not a host!!", "--port", "8000"], "--host 'not a host!!': cannot resolve"),
            (["up", "--host", "not a host!!", "--port", "8000"], "--host 'not a host!!': cannot resolve"),
            # TEST-NET-1 (RFC 5737): an address, but none of this machine's
            (["api", "--host", "192.0.2.1", "--port", "8000"], "--host '192.0.2.1': not an address"),
        ]
        for argv, reason in cases:
            out = _cli(argv, env)
            assert out.returncode == 2, out.stderr
            assert out.stderr.startswith(f"hvwatch {argv[0]}: error: {reason}"), out.stderr
            assert out.stderr.count("\n") == 1 and "serving" not in out.stderr, out.stderr
    assert list(_up_tmp(tmp_path).glob("hvwatch-up-*")) == []  # `up` made no folder: nothing started


def test_up_refuses_missing_models_before_starting_anything(tmp_path: Path) -> None:
    """The worker found HVWATCH_ARTIFACTS_DIR empty only after `up` had started redis and the API,
    and `up` exited 1. Now one line naming the variable, exit 2, and no redis folder made."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("HVWATCH_")}
    env.update({"HVWATCH_ARTIFACTS_DIR": str(tmp_path / "nonexistent"), "TMPDIR": str(_up_tmp(tmp_path))})
    out = _cli(["up", "--port", str(free_port())], env)
    assert out.returncode == 2, out.stderr
    assert out.stderr.startswith(f"hvwatch up: error: HVWATCH_ARTIFACTS_DIR ({tmp_path / 'nonexistent'}): ")
    assert out.stderr.count("\n") == 1 and out.stdout == "", (out.stdout, out.stderr)
    # (the folder: something the worker's imports load leaves a file of its own in TMPDIR)
    assert list(_up_tmp(tmp_path).glob("hvwatch-up-*")) == []
