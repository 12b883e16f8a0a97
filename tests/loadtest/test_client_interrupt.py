"""A load test cut short by SIGINT, SIGTERM or SIGHUP still drains, scores and reports the steps it sent."""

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
from pty_terminal import Terminal

from loadtest.client import StopRequest
from loadtest.demo import ServiceProcess, hvwatch_command

pytestmark = pytest.mark.slow


def test_one_count_of_signals_over_every_phase_and_the_second_aborts() -> None:
    previous = signal.getsignal(signal.SIGTERM)
    with pytest.raises(SystemExit) as aborted, StopRequest().python_handlers() as signals:
        signals.phase = "reporting"
        os.kill(os.getpid(), signal.SIGTERM)  # while the report is made: only noted
        assert (signals.signal, signals.count) == ("SIGTERM", 1)
        os.kill(os.getpid(), signal.SIGTERM)  # the second, whatever the phase: aborts
    assert aborted.value.code == 128 + signal.SIGTERM
    assert signal.getsignal(signal.SIGTERM) is previous  # the handler before it, not the default


def test_sighup_stops_as_sigterm_does_but_never_aborts() -> None:
    """A closed terminal sends SIGHUP twice (the shell passes its own on, then the kernel sends the
    foreground job another when the shell exits): the second must not cost the report."""
    previous = signal.getsignal(signal.SIGHUP)
    with pytest.raises(SystemExit) as aborted, StopRequest().python_handlers() as signals:
        os.kill(os.getpid(), signal.SIGHUP)
        assert (signals.signal, signals.count, signals.requested.is_set()) == ("SIGHUP", 1, True)
        os.kill(os.getpid(), signal.SIGHUP)  # the same closed terminal again: no abort
        assert (signals.signal, signals.count) == ("SIGHUP", 1)
        os.kill(os.getpid(), signal.SIGTERM)  # someone asks again: aborts as SIGTERM would
    assert aborted.value.code == 128 + signal.SIGTERM
    assert signal.getsignal(signal.SIGHUP) is previous


def test_in_the_event_loop_a_signal_stops_the_sending_or_cuts_the_drain() -> None:
    async def body(phase: str) -> tuple[bool, bool]:
        with signals.loop_handlers():
            signals.phase = phase
            os.kill(os.getpid(), signal.SIGINT)
            assert signals.requested is not None and signals.drain_cut is not None
            await asyncio.wait_for(signals.requested.wait(), timeout=5)
            return signals.requested.is_set(), signals.drain_cut.is_set()

    for phase, cut in (("sending", False), ("draining", True)):
        with StopRequest().python_handlers() as signals:
            assert asyncio.run(body(phase)) == (True, cut)
            assert signals.signal == "SIGINT"


def test_a_signal_before_the_event_loop_stops_the_sending_at_once() -> None:
    async def body() -> bool:
        with signals.loop_handlers():
            return signals.requested is not None and signals.requested.is_set()

    with StopRequest().python_handlers() as signals:
        os.kill(os.getpid(), signal.SIGINT)  # e.g. while the subscription connects
        assert asyncio.run(body())


def test_a_signal_the_parent_ignores_stays_ignored() -> None:
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)  # as a script's background job
    try:
        with StopRequest().python_handlers():
            assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, previous)


@pytest.fixture(scope="module")
def recorded_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from loadtest.scenarios import builtin_world
    from loadtest.simulate import simulate

    out = tmp_path_factory.mktemp("interrupt") / "run"
    simulate(builtin_world("highway"), 1.0, 3, out, progress=False)
    return out


def _batches_accepted(url: str) -> float:
    import httpx

    text = httpx.get(f"{url}/metrics", timeout=5).text
    line = next((ln for ln in text.splitlines()
                 if ln.startswith('hvwatch_ingest_requests_total{code="202",endpoint="shares:batch"}')), None)
    return float(line.rsplit(" ", 1)[1]) if line else 0.0


# the service a realtime load test runs against (the client subscribes with the token in a header)
REALTIME_ENV = {"HVWATCH_CAV_TOKENS": "cav-t", "HVWATCH_SUBSCRIBER_TOKENS": "sub-t",
                "HVWATCH_PREDICTOR": "cv", "HVWATCH_MAX_CLOCK_SKEW_S": "0", "HVWATCH_WS_QUERY_TOKEN": "0"}


def realtime_loadtest(recorded_run: Path, url: str, out: Path) -> list[str]:
    """`hvwatch loadtest` replaying the recorded run at 10 Hz through a gateway, its report to `out`."""
    return [*hvwatch_command(), "loadtest", "--replay", str(recorded_run), "--rate", "realtime", "--gateway",
            "--url", url, "--token", "cav-t", "--sub-token", "sub-t", "--json", str(out)]


@pytest.mark.parametrize(("sig", "status"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_an_interrupted_cli_run_writes_its_report(tmp_path: Path, recorded_run: Path, sig: signal.Signals,
                                                  status: int) -> None:
    from loadtest.simulate import load_run

    out = tmp_path / "report.json"
    with ServiceProcess(env=REALTIME_ENV, log_path=tmp_path / "service.log") as service:
        service.wait_ready()
        client = subprocess.Popen(realtime_loadtest(recorded_run, service.url, out),
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 60
        while _batches_accepted(service.url) < 50:  # 5 s of the 60 s run (one batch per step)
            assert client.poll() is None and time.monotonic() < deadline, client.communicate()[1][-2000:]
            time.sleep(0.2)
        client.send_signal(sig)
        stdout, stderr = client.communicate(timeout=90)
    assert client.returncode == status, stderr[-2000:]
    assert f"{sig.name}: stopping" in stderr
    assert f"interrupted by {sig.name}" in stdout and f"report: {out}" in stdout
    report = json.loads(out.read_text())
    assert report["interrupted"] == sig.name
    assert 50 <= report["steps"] < report["steps_planned"]
    assert report["requests"] > 0 and report["http_errors"] == {}
    assert report["drained"] and report["alarms"]["lost"] == 0
    # scored: the abnormal HVs that switched within the steps sent, not those the cut came before
    run = load_run(recorded_run)
    last_step = int(np.unique(run.step)[report["steps"] - 1])
    switches = [a["switch_step"] for a in run.meta["abnormal"]]
    assert report["detection"]["n_abnormal"] == sum(s <= last_step for s in switches)
    assert report["detection"]["n_abnormal"] < len(switches)


def test_messages_a_batch_refused_by_the_rate_limit_are_counted(tmp_path: Path, recorded_run: Path) -> None:
    """Found by the review: a 202 batch with messages refused as rate_limited counted as fully sent."""
    from loadtest.client import LoadConfig, format_summary, replay_source, run_load

    env = {"HVWATCH_CAV_TOKENS": "cav-t", "HVWATCH_SUBSCRIBER_TOKENS": "sub-t", "HVWATCH_PREDICTOR": "cv",
           "HVWATCH_MAX_CLOCK_SKEW_S": "0", "HVWATCH_CAV_MAX_MESSAGES_PER_S": "5",
           "HVWATCH_CAV_BURST_MESSAGES": "5"}
    with ServiceProcess(env=env, log_path=tmp_path / "service.log") as service:
        service.wait_ready()
        cfg = LoadConfig(url=service.url, cav_token="cav-t", sub_token="sub-t", rate="max", gateway=True,
                         progress=False, drain_timeout_s=5.0)
        report = run_load(replay_source(recorded_run, 1), cfg)
    # at the max rate every CAV posts far faster than 5 per second: all but its first few refused
    assert report["http_errors"] == {} and report["rate_limited_messages"] > 0
    assert "messages rate-limited in batches" in format_summary(report)


def test_a_load_test_whose_terminal_closed_still_writes_its_report(tmp_path: Path, recorded_run: Path,
                                                                   terminal: Terminal) -> None:
    """Found by a review: SIGHUP (the terminal window closed, an ssh session dropped) killed the load
    test without its report; and after the hang-up every print to the terminal fails (EIO)."""
    out = tmp_path / "report.json"
    with ServiceProcess(env=REALTIME_ENV, log_path=tmp_path / "service.log") as service:
        service.wait_ready()
        client = terminal.popen(realtime_loadtest(recorded_run, service.url, out))
        try:
            deadline = time.monotonic() + 60
            while _batches_accepted(service.url) < 50:  # 5 s of the 60 s run (one batch per step)
                assert client.poll() is None and time.monotonic() < deadline, terminal.drain()[-2000:]
                terminal.drain()  # as a terminal shows it: the progress bar must not block
                time.sleep(0.2)
            terminal.hang_up()
            assert client.wait(timeout=90) == 128 + signal.SIGHUP
        finally:
            if client.poll() is None:
                client.kill()
                client.wait()
    report = json.loads(out.read_text())
    assert report["interrupted"] == "SIGHUP"
    assert 50 <= report["steps"] < report["steps_planned"]
    assert report["drained"] and report["http_errors"] == {}


def test_a_second_run_soon_after_the_first_has_none_of_its_messages_refused(tmp_path: Path,
                                                                            recorded_run: Path) -> None:
    """Found by an SRE review: every run numbered each CAV's messages from 0, so a run within the
    replay guards' lifetime (120 s) of another had its batches' messages refused as conflicts, with
    202s and no error counted: fewer alarms, and nothing in the report said why. A run's seqs start
    at its start time (us) now, and messages a batch refused as conflicts or duplicates are counted."""
    from loadtest.client import LoadConfig, replay_source, run_load

    env = {"HVWATCH_CAV_TOKENS": "cav-t", "HVWATCH_SUBSCRIBER_TOKENS": "sub-t", "HVWATCH_PREDICTOR": "cv",
           "HVWATCH_MAX_CLOCK_SKEW_S": "0"}
    with ServiceProcess(env=env, log_path=tmp_path / "service.log") as service:
        service.wait_ready()
        cfg = LoadConfig(url=service.url, cav_token="cav-t", sub_token="sub-t", rate="max", gateway=True,
                         progress=False, drain_timeout_s=5.0)
        reports = [run_load(replay_source(recorded_run, 1), cfg) for _ in range(2)]
    for report in reports:
        assert report["http_errors"] == {} and report["conflict_messages"] == 0, report["error_samples"]
        assert report["duplicate_messages"] == 0 and report["alarms"]["unique"] > 0
