"""`hvwatch api`, `hvwatch worker` and `hvwatch up` (everything on one machine).

`up`: with no `HVWATCH_REDIS_URL` it starts a private `redis-server` child on a unix socket in a
0700 temporary folder (no TCP port, no persistence), then the API (uvicorn) and N workers as child processes,
each in its own session so that only `up` signals them, and each told by the kernel to stop
(SIGTERM) when `up` dies, even by SIGKILL (Linux `PR_SET_PDEATHSIG`: orphans held the port and the
socket, and answered the next `up`'s health check). With no `HVWATCH_CAV_TOKENS` /
`HVWATCH_SUBSCRIBER_TOKENS` it makes random ones and prints them. Ctrl-C (SIGINT) or SIGTERM stops
the API, then the workers (each finishes its batch), then Redis; if any child dies, its own
redis-server included, `up` stops the others and exits non-zero (a dead redis-server with the last
lines of its own log, kept in the folder). Before anything starts, `up` refuses an address it cannot
listen on (naming --host or --port, whichever is at fault, as `api` does) and loads the worker's
models once, so a bad HVWATCH_ARTIFACTS_DIR is one line, not a worker dying after redis and the API.
The folder goes at the stop; a folder left by an `up` that was killed (SIGKILL) is removed by the
next `up` of the same user. `api` exits 0 on SIGTERM, as the worker does.
"""

from __future__ import annotations

import ctypes
import errno
import functools
import os
import secrets
import shutil
import signal
import socket
import stat
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Callable
from pathlib import Path
from typing import Any

from services import logs
from services.cli import CliError
from services.settings import Settings, get_settings, unknown_variables


def _require_redis(settings: Settings) -> None:
    """A Redis URL is set, and the server there, if it answers, accepts it (password, db index).

    A server that does not answer yet is fine (the API answers 503 and the worker waits until it
    does); one that refuses the credentials or the db would refuse them forever: the API served 503s
    and a worker crashed with redis-py's traceback (a bad db index) or waited for good (a bad password)."""
    import redis

    if not settings.redis_url:
        raise CliError(
            "HVWATCH_REDIS_URL is not set (e.g. redis://127.0.0.1:6379/0); `hvwatch up` starts one"
        )
    if settings.redis_cluster:
        return  # a cluster client connects to its nodes as it is made: the worker's retry loop handles it
    client = redis.Redis.from_url(settings.redis_url, socket_connect_timeout=2.0, socket_timeout=2.0)
    try:
        client.ping()
    except redis.AuthenticationError as exc:  # a ConnectionError subclass: checked first
        raise CliError(f"HVWATCH_REDIS_URL: the server refused the credentials ({exc})") from None
    except (redis.ConnectionError, redis.TimeoutError):
        pass  # not up yet: the API and the worker wait for it
    except redis.ResponseError as exc:  # e.g. a db index the server lacks, or NOAUTH
        raise CliError(f"HVWATCH_REDIS_URL: the server refused it ({exc})") from None
    finally:
        client.close()


def _settings(component: str) -> Settings:
    """The process's settings, after a line for each HVWATCH_* variable that names no setting."""
    settings = get_settings()
    for variable in unknown_variables(os.environ):
        logs.log(component, f"{variable} is not a setting (a typo?): ignored; `hvwatch settings` lists them")
    return settings


def run_api(args: Any) -> int:
    import uvicorn

    from api.app import create_app

    settings = _settings("api")
    _require_redis(settings)
    if not 0 < args.port < 65536:
        raise CliError(f"--port must be in 1..65535, got {args.port}")
    # before create_app: uvicorn would log "serving", then fail to bind with its own exit status 3
    refuse_unbindable(args.host, args.port)
    try:
        uvicorn.run(
            create_app(settings),
            host=args.host,
            port=args.port,
            log_level="warning",
            access_log=False,
            loop="uvloop",
            http="httptools",
            ws="websockets-sansio",
            lifespan="on",
        )
    except SystemExit as exc:
        # uvicorn re-raises the signal that stopped it once it has shut down, and the CLI's SIGTERM
        # handler makes that exit 143, which systemd counts as a failure: a stop asked for is a
        # clean stop, as the worker's (uvicorn's own failures exit 1 and pass through)
        if exc.code != 143:
            raise
    return 0


def load_worker_models(settings: Settings) -> tuple[Any, Any]:
    """The worker's predictor and detector (`services.worker.load_models`), or the one-line CliError
    naming what is wrong: `worker` runs on them, `up` loads them once to refuse before it starts."""
    from models.runtime import ModelFileError
    from services import worker

    try:
        return worker.load_models(settings)
    except (FileNotFoundError, ModelFileError) as exc:  # a missing or damaged artifact: one line
        raise CliError(f"HVWATCH_ARTIFACTS_DIR ({settings.artifacts_dir}): {exc}") from None
    except ValueError as exc:  # e.g. a calibration without HVWATCH_NOISE_LEVEL's section: its own words
        raise CliError(str(exc)) from None


def run_worker(args: Any) -> int:
    from services import worker
    from services.deployment import DeploymentConflict

    settings = _settings("worker")
    _require_redis(settings)
    models = load_worker_models(settings)
    try:
        return worker.run(settings, args.name, models)
    except DeploymentConflict as exc:  # at its first heartbeat (nothing taken), or met later (all given up)
        raise CliError(str(exc)) from None


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


PR_SET_PDEATHSIG = 1  # linux/prctl.h


def die_with_parent(parent_pid: int) -> None:
    """Run in each child of `up` before it execs: SIGTERM when `up` dies, however it dies."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):  # not Linux: a killed `up`'s children are left to stop by hand
        return
    if os.getppid() != parent_pid:  # `up` died between the fork and the prctl: nobody to serve
        os._exit(1)


def refuse_unbindable(host: str, port: int) -> None:
    """CliError naming --host or --port, whichever is at fault, unless a listening socket can be bound
    there as uvicorn binds it (IPv6 when the host has a colon). `up` waits for its API's /healthz:
    another process on the port (a stale `up`'s API) answered it; `api` logged "serving", then failed
    inside uvicorn with its own exit status."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn: TIME_WAIT is no user
        try:
            probe.bind((host, port))
        except socket.gaierror as exc:  # bind resolves a name: this one resolves to nothing
            raise CliError(f"--host {host!r}: cannot resolve it ({exc.strerror})") from None
        except OverflowError:  # the CLI's type refuses these; a caller's own namespace may not
            raise CliError(f"--port must be in 1..65535, got {port}") from None
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise CliError(f"--port {port}: cannot listen on {host}:{port} ({exc.strerror})") from None
            if exc.errno == errno.EACCES:
                raise CliError(f"--port {port}: cannot listen on {host}:{port} ({exc.strerror}: a port "
                               "below 1024 needs root or CAP_NET_BIND_SERVICE)") from None
            if exc.errno == errno.EADDRNOTAVAIL:
                raise CliError(f"--host {host!r}: not an address of this machine ({exc.strerror})") from None
            raise CliError(f"--host {host!r}: cannot listen on {host}:{port} ({exc.strerror})") from None


REDIS_LOG = "redis.log"  # redis-server's own log, in `up`'s folder: shown when it fails, gone at the stop
UP_PID_FILE = "up.pid"  # in `up`'s folder: a later `up` removes the folders of `up`s that are dead


def redis_log_tail(workdir: Path, lines: int = 5) -> str:
    """The last lines of `up`'s redis-server log, as a suffix of an error message ('' if none)."""
    try:
        tail = (workdir / REDIS_LOG).read_text(errors="replace").strip().splitlines()[-lines:]
    except OSError:
        return ""
    return "".join(f"\n  redis-server: {line}" for line in tail)


def remove_stale_workdirs(parent: Path | None = None) -> list[Path]:
    """Remove the folders of earlier `up`s of this user that were killed (SIGKILL, a power cut) before
    they could remove them: a real folder (not a link), this user's, naming a pid that no process has,
    whose redis socket (if any) answers no connection (an `up` in another pid namespace sharing /tmp
    still has a live one). Any other is left, one naming no pid included. Those removed."""
    removed = []
    for folder in Path(parent or tempfile.gettempdir()).glob("hvwatch-up-*"):
        try:
            info = folder.lstat()
            if not stat.S_ISDIR(info.st_mode) or info.st_uid != os.getuid():
                continue
            pid = int((folder / UP_PID_FILE).read_text())
        except (OSError, ValueError):
            continue
        try:
            os.kill(pid, 0)
            continue  # alive (or another user's process that took its pid: left alone)
        except ProcessLookupError:
            pass
        except PermissionError:
            continue
        if _answers(folder / "redis.sock"):
            continue
        shutil.rmtree(folder, ignore_errors=True)
        removed.append(folder)
    return removed


def _answers(sock: Path) -> bool:
    """Whether something may listen on a unix socket: only no such file or a refused connection
    prove it dead (a live server with a full backlog fails at once with EAGAIN, a slow one times out)."""
    with socket.socket(socket.AF_UNIX) as probe:
        probe.settimeout(0.2)
        try:
            probe.connect(str(sock))
        except (FileNotFoundError, ConnectionRefusedError):
            return False
        except OSError:
            return True
        return True


def start_redis(workdir: Path) -> tuple[subprocess.Popen[bytes], str]:
    """A private redis-server: no TCP port, a unix socket in `workdir` (mode 0700, as mkdtemp makes
    it) that only this user can open, and nothing written to disk but its own log (no data) beside
    it. On 127.0.0.1 without a password, any local user could read the raw positions or forge
    alarms."""
    exe = shutil.which("redis-server")
    if exe is None:
        raise CliError(
            "redis-server is not installed (apt-get install redis-server) and HVWATCH_REDIS_URL is unset"
        )
    sock = workdir / "redis.sock"
    proc = subprocess.Popen(
        [
            exe,
            "--port",
            "0",
            "--unixsocket",
            str(sock),
            "--unixsocketperm",
            "700",
            "--save",
            "",
            "--appendonly",
            "no",
            "--dir",
            str(workdir),
            "--logfile",
            str(workdir / REDIS_LOG),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
        preexec_fn=functools.partial(die_with_parent, os.getpid()),
    )
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise CliError(f"redis-server exited with status {proc.returncode}{redis_log_tail(workdir)}")
        try:
            with socket.socket(socket.AF_UNIX) as probe:
                probe.settimeout(0.2)
                probe.connect(str(sock))
                return proc, f"unix://{sock}?db=0"
        except OSError:
            time.sleep(0.05)
    proc.kill()
    raise CliError("redis-server did not start within 10 s")


def _wait_http(url: str, proc: subprocess.Popen[bytes], timeout_s: float,
               stopping: Callable[[], bool] = lambda: False) -> bool:
    """Wait for `url` to answer 200: True; False as soon as `stopping()` (a Ctrl-C meanwhile)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if stopping():
            return False
        if proc.poll() is not None:
            raise CliError(f"the API exited with status {proc.returncode} while starting")
        try:
            with urllib.request.urlopen(url, timeout=0.5) as reply:
                if reply.status == 200:
                    return True
        except OSError:
            time.sleep(0.1)
    raise CliError(f"the API did not answer {url} within {timeout_s:.0f} s")


def _stop(procs: list[tuple[str, subprocess.Popen[bytes]]], timeout_s: float = 15.0) -> None:
    for _name, proc in procs:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + timeout_s
    for name, proc in procs:
        try:
            proc.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            print(f"hvwatch up: {name} did not stop in time; killing it", file=sys.stderr)
            proc.kill()
            proc.wait()


def run_up(args: Any) -> int:
    settings = _settings("up")
    if args.workers < 1:
        raise CliError(f"--workers must be at least 1, got {args.workers}")
    if not 0 < args.port < 65536:
        raise CliError(f"--port must be in 1..65535, got {args.port}")
    refuse_unbindable(args.host, args.port)
    # the worker's models, loaded here once: a bad HVWATCH_ARTIFACTS_DIR (or calibration) is refused
    # before redis and the API start, not found by a worker that dies once they run
    load_worker_models(settings)
    env = dict(os.environ)
    redis_proc = None
    stopping = False

    def on_signal(signum: int, _frame: Any) -> None:
        nonlocal stopping
        stopping = True

    # first: a Ctrl-C from here on stops `up` through `finally`, so its folder never outlives it
    # without its pid (a folder naming no pid is never taken for stale)
    # SIGHUP too (the terminal closed), unless the caller ignores it (nohup): like SIGTERM, `up`
    # then stops its children and removes its folder instead of dying with the folder left behind
    stop_signals = [signal.SIGINT, signal.SIGTERM]
    if signal.getsignal(signal.SIGHUP) is not signal.SIG_IGN:
        stop_signals.append(signal.SIGHUP)
    previous = {sig: signal.signal(sig, on_signal) for sig in stop_signals}
    children: list[tuple[str, subprocess.Popen[bytes]]] = []
    workdir: Path | None = None
    try:
        remove_stale_workdirs()
        workdir = Path(tempfile.mkdtemp(prefix="hvwatch-up-"))
        (workdir / UP_PID_FILE).write_text(str(os.getpid()))
        if settings.redis_url:
            redis_url = settings.redis_url
        elif settings.redis_cluster:
            raise CliError("HVWATCH_REDIS_CLUSTER=1 needs HVWATCH_REDIS_URL: a node of the cluster")
        else:
            redis_proc, redis_url = start_redis(workdir)
            print(f"hvwatch up: started redis-server at {redis_url}", flush=True)
        env["HVWATCH_REDIS_URL"] = redis_url
        if not settings.cav_tokens:
            env["HVWATCH_CAV_TOKENS"] = f"cav-{secrets.token_urlsafe(12)}"
            print(f"hvwatch up: CAV token {env['HVWATCH_CAV_TOKENS']}", flush=True)
        if not settings.subscriber_tokens:
            env["HVWATCH_SUBSCRIBER_TOKENS"] = f"sub-{secrets.token_urlsafe(12)}"
            print(f"hvwatch up: subscriber token {env['HVWATCH_SUBSCRIBER_TOKENS']}", flush=True)
        cli = [sys.executable, "-m", "services.cli"]
        for i in range(args.workers):
            proc = subprocess.Popen(
                [*cli, "worker", "--name", f"up-{os.getpid()}-w{i}"], env=env, start_new_session=True,
                preexec_fn=functools.partial(die_with_parent, os.getpid()),
            )
            children.append((f"worker {i}", proc))
        api = subprocess.Popen(
            [*cli, "api", "--host", args.host, "--port", str(args.port)], env=env, start_new_session=True,
            preexec_fn=functools.partial(die_with_parent, os.getpid()),
        )
        children.insert(0, ("api", api))
        host = "127.0.0.1" if args.host in ("0.0.0.0", "::") else args.host
        if not _wait_http(f"http://{host}:{args.port}/healthz", api, timeout_s=60, stopping=lambda: stopping):
            print("hvwatch up: stopping (before the API was up)", flush=True)
            return 0
        print(
            f"hvwatch up: API at http://{host}:{args.port} with {args.workers} worker(s); Ctrl-C stops all",
            flush=True,
        )
        print(f"hvwatch up: live alarms page at http://{host}:{args.port}/operator", flush=True)
        watched = children + ([("redis-server", redis_proc)] if redis_proc is not None else [])
        while not stopping:
            for name, proc in watched:
                if proc.poll() is not None:
                    why = redis_log_tail(workdir) if proc is redis_proc else ""
                    print(
                        f"hvwatch up: {name} exited with status {proc.returncode}; stopping{why}",
                        file=sys.stderr,
                    )
                    return 1
            time.sleep(0.2)
        print("hvwatch up: stopping", flush=True)
        return 0
    finally:
        _stop(children)
        if redis_proc is not None:
            _stop([("redis-server", redis_proc)])
        if workdir is not None:
            shutil.rmtree(workdir, ignore_errors=True)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
