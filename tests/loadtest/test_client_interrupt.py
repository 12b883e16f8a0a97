"""A load test cut short by SIGINT or SIGTERM still drains, scores and reports the steps it sent."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from loadtest.client import stop_sending_on_signals
from loadtest.demo import ServiceProcess, hvwatch_command

pytestmark = pytest.mark.slow


def test_the_first_signal_requests_a_stop_and_the_second_aborts() -> None:
    previous = signal.getsignal(signal.SIGTERM)
    seen: list[str | None] = []

    async def body() -> None:
        with stop_sending_on_signals(True) as request:
            os.kill(os.getpid(), signal.SIGTERM)
            await asyncio.wait_for(request.requested.wait(), timeout=5)
            seen.append(request.signal)
            os.kill(os.getpid(), signal.SIGTERM)  # the second: aborts as the signal would
            await asyncio.sleep(5)
            seen.append("not aborted")

    with pytest.raises(SystemExit) as aborted:
        asyncio.run(body())
    assert aborted.value.code == 128 + signal.SIGTERM and seen == ["SIGTERM"]
    assert signal.getsignal(signal.SIGTERM) is previous  # the handler before it, not the default


def test_disabled_it_leaves_the_signals_alone() -> None:
    previous = signal.getsignal(signal.SIGINT)

    async def body() -> None:
        with stop_sending_on_signals(False):
            assert signal.getsignal(signal.SIGINT) is previous

    asyncio.run(body())


def test_an_interrupted_cli_run_writes_its_report_and_exits_130(tmp_path: Path) -> None:
    from loadtest.scenarios import builtin_world
    from loadtest.simulate import load_run, simulate

    run_dir = tmp_path / "run"
    simulate(builtin_world("highway"), 1.0, 3, run_dir, progress=False)
    env = {"HVWATCH_CAV_TOKENS": "cav-t", "HVWATCH_SUBSCRIBER_TOKENS": "sub-t",
           "HVWATCH_PREDICTOR": "cv", "HVWATCH_MAX_CLOCK_SKEW_S": "0",
           "HVWATCH_WS_QUERY_TOKEN": "0"}  # the client subscribes with the token in a header
    out = tmp_path / "report.json"
    with ServiceProcess(env=env, log_path=tmp_path / "service.log") as service:
        service.wait_ready()
        client = subprocess.Popen(
            [*hvwatch_command(), "loadtest", "--replay", str(run_dir), "--rate", "realtime", "--gateway",
             "--url", service.url, "--token", "cav-t", "--sub-token", "sub-t", "--json", str(out)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        time.sleep(12.0)  # start-up, then some seconds of the 60 s run at 10 steps/s
        client.send_signal(signal.SIGINT)
        stdout, stderr = client.communicate(timeout=90)
    assert client.returncode == 130, stderr[-2000:]
    assert "SIGINT: the sending stops" in stderr
    assert "interrupted by SIGINT" in stdout and f"report: {out}" in stdout
    report = json.loads(out.read_text())
    assert report["interrupted"] == "SIGINT"
    assert 0 < report["steps"] < report["steps_planned"]
    assert report["requests"] > 0 and report["http_errors"] == {}
    assert report["drained"] and report["alarms"]["lost"] == 0
    # scored: the abnormal HVs that switched within the steps sent, not those the cut came before
    run = load_run(run_dir)
    last_step = int(np.unique(run.step)[report["steps"] - 1])
    switches = [a["switch_step"] for a in run.meta["abnormal"]]
    assert report["detection"]["n_abnormal"] == sum(s <= last_step for s in switches)
    assert report["detection"]["n_abnormal"] < len(switches)
