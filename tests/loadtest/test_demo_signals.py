"""The demo's `hvwatch up` never outlives the demo: a SIGKILLed demo (nothing of its own runs) takes
the service down through the kernel (`PR_SET_PDEATHSIG`), and SIGTERM or SIGHUP (a `kill`, the
terminal closed) stops it as Ctrl-C does. Found by a review: a SIGKILL or a SIGHUP left `up`, its
redis-server, API and worker running, reparented to pid 1. bench-e2e starts the service with the
same `ServiceProcess`."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from processes import alive, wait_gone
from pty_terminal import Terminal

from loadtest.bench_e2e import process_tree
from services.paths import REPO_ROOT

pytestmark = pytest.mark.slow


def service_of(demo: subprocess.Popen, log: Path, timeout_s: float = 120.0) -> dict[int, str]:
    """pid -> role of the demo's `up` and its children, once the demo has begun sending (its
    redis-server, API and worker run)."""
    deadline = time.monotonic() + timeout_s
    while "every CAV posting" not in log.read_text():
        assert demo.poll() is None and time.monotonic() < deadline, log.read_text()[-2000:]
        time.sleep(0.2)
    service = {pid: role for pid, role in process_tree(demo.pid).items() if pid != demo.pid}
    assert {"up", "redis", "api", "worker"} <= set(service.values()), service
    return service


def _stop_stack(demo: subprocess.Popen, service: dict[int, str]) -> None:
    if demo.poll() is None:
        demo.kill()
        demo.wait()
    for pid in service:
        if alive(pid):
            os.kill(pid, signal.SIGKILL)


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM, signal.SIGHUP], ids=lambda s: s.name)
def test_the_demo_takes_its_service_down_however_it_dies(tmp_path: Path, sig: signal.Signals) -> None:
    out, log = tmp_path / "demo.json", tmp_path / "demo.log"
    with log.open("w") as log_file:
        demo = subprocess.Popen(
            [sys.executable, "-m", "loadtest.demo", "--minutes", "0.5", "--json", str(out), "--quiet"],
            cwd=REPO_ROOT, stdout=log_file, stderr=subprocess.STDOUT)
    service: dict[int, str] = {}
    try:
        service = service_of(demo, log)
        demo.send_signal(sig)  # while the load test runs
        demo.wait(timeout=60)
        left = wait_gone(set(service), timeout_s=30)
        assert not left, f"left running after {sig.name}: {[service[pid] for pid in left]}"
        assert not out.exists()  # stopped before the end: no report
        if sig == signal.SIGKILL:  # nothing of the demo ran: the kernel's SIGTERM stopped `up`
            assert demo.returncode == -signal.SIGKILL
        else:  # unwound as a Ctrl-C: the demo stopped the service itself, and says so
            said = log.read_text()
            assert demo.returncode == 128 + sig, said[-2000:]
            assert f"demo: {sig.name}: stopping the service" in said and "service stopped" in said
    finally:
        _stop_stack(demo, service)


def test_closing_the_demos_terminal_stops_it_and_its_service(tmp_path: Path, terminal: Terminal) -> None:
    """The terminal window closed: SIGHUP, and every print after it fails (EIO) unless the demo
    stops writing to the terminal; it stops the service and exits 129, not with a traceback."""
    demo = terminal.popen([sys.executable, "-m", "loadtest.demo", "--minutes", "0.5", "--json",
                           str(tmp_path / "demo.json"), "--quiet"], cwd=REPO_ROOT)
    service: dict[int, str] = {}
    try:
        deadline = time.monotonic() + 120
        while "every CAV posting" not in terminal.drain():  # the load test runs
            assert demo.poll() is None and time.monotonic() < deadline, terminal.drain()[-2000:]
            time.sleep(0.2)
        service = {pid: role for pid, role in process_tree(demo.pid).items() if pid != demo.pid}
        assert {"up", "redis", "api", "worker"} <= set(service.values())
        terminal.hang_up()
        assert demo.wait(timeout=60) == 128 + signal.SIGHUP
        left = wait_gone(set(service), timeout_s=30)
        assert not left, f"left running: {[service[pid] for pid in left]}"
    finally:
        _stop_stack(demo, service)
