"""`make demo` (`python -m loadtest.demo`): the whole product on one machine, end to end, in a few minutes.

1. starts `hvwatch up` as a child process (its embedded redis-server, the API and a worker), with
   demo tokens and settings passed through `HVWATCH_*` environment variables, and waits for /readyz;
2. runs the highway load test: a live SUMO simulation (seed 0) whose CAVs post their shares at max
   rate (`loadtest.client`, per-CAV requests), subscribed to the alarms over WebSocket;
3. prints the summary table (alarms, detection rate, false alarms, ADD, latency) and writes the
   report to `reports/demo.json`;
4. stops everything (SIGINT to `hvwatch up`, which stops its children; SIGKILL only as a last resort).

Ctrl-C (SIGINT), SIGTERM or SIGHUP (the terminal closed) stops the demo at once: the service is
stopped and nothing is written (exit 130, 143, 129). `hvwatch up` is also told by the kernel to stop
(SIGTERM) when the demo dies however it dies, SIGKILL included (`PR_SET_PDEATHSIG`, as `up` does
for its own children): before, a killed demo left `up`, its redis-server, API and worker running.

Settings the demo chooses and why:
- `HVWATCH_MAX_CLOCK_SKEW_S=0`: at max rate simulated time runs ahead of the wall clock.
- `HVWATCH_DUE_GRACE_MS=500`: at max rate a step's requests all land before the next step is sent, so
  a region step is processed when the next one arrives; the grace only ends the very last step.
"""

from __future__ import annotations

import argparse
import functools
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from services.files import write_json
from services.paths import CACHE_DIR, REPO_ROOT, REPORTS_DIR
from services.run import die_with_parent  # `up`'s own guard for its children, reused for `up`
from services.settings import artifacts_dir

DEMO_CAV_TOKEN = "demo-cav-token"
DEMO_SUB_TOKEN = "demo-subscriber-token"
DEFAULT_MINUTES = 3.0
READY_TIMEOUT_S = 120.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def hvwatch_command() -> list[str]:
    """`hvwatch` of this interpreter's environment (the console script, or the module)."""
    exe = Path(sys.executable).with_name("hvwatch")
    if exe.is_file():
        return [str(exe)]
    return [sys.executable, "-m", "services.cli"]


class ServiceProcess:
    """`hvwatch up` as a child process: start, wait until ready, stop cleanly. A context manager.

    `up` gets SIGTERM from the kernel when the thread that started it ends (`PR_SET_PDEATHSIG` is
    per thread): start it from the thread that lives as long as the service is wanted (the main
    thread in the demo, bench-e2e and the tests)."""

    def __init__(self, port: int | None = None, workers: int = 1, env: dict[str, str] | None = None,
                 log_path: Path | None = None) -> None:
        self.port = port or free_port()
        self.workers = workers
        self.url = f"http://127.0.0.1:{self.port}"
        self.env = dict(os.environ)
        self.env.pop("HVWATCH_REDIS_URL", None)  # none given: `up` starts its own redis-server
        self.env.update(env or {})
        self.log_path = log_path
        self.proc: subprocess.Popen | None = None
        self._log: Any = None

    def start(self) -> ServiceProcess:
        cmd = [*hvwatch_command(), "up", "--host", "127.0.0.1", "--port", str(self.port),
               "--workers", str(self.workers)]
        if self.log_path is not None:
            self.log_path.parent.mkdir(parents=True, exist_ok=True)
            self._log = open(self.log_path, "wb")  # noqa: SIM115 - closed in stop()
        out = self._log if self._log is not None else subprocess.DEVNULL
        # its own session: a Ctrl-C at the terminal reaches the demo, which then stops the service
        # itself; and SIGTERM from the kernel if we die without stopping it (SIGKILL, a crash), which
        # `up` handles as a Ctrl-C, its own children dying with it the same way
        self.proc = subprocess.Popen(cmd, env=self.env, cwd=REPO_ROOT, stdout=out, stderr=subprocess.STDOUT,
                                     start_new_session=True,
                                     preexec_fn=functools.partial(die_with_parent, os.getpid()))
        return self

    def wait_ready(self, timeout_s: float = READY_TIMEOUT_S) -> dict[str, Any]:
        import httpx

        deadline = time.monotonic() + timeout_s
        last: Any = None
        while time.monotonic() < deadline:
            if self.proc is not None and self.proc.poll() is not None:
                raise RuntimeError(f"`hvwatch up` exited with status {self.proc.returncode}"
                                   f"{self._log_tail()}")
            try:
                resp = httpx.get(f"{self.url}/readyz", timeout=2.0)
                last = resp.json()
                if resp.status_code == 200 and last.get("ready"):
                    return last
            except (httpx.HTTPError, ValueError):
                pass
            time.sleep(0.25)
        raise RuntimeError(f"`hvwatch up` not ready after {timeout_s:.0f} s (last /readyz: {last})"
                           f"{self._log_tail()}")

    def _log_tail(self, n: int = 15) -> str:
        if self.log_path is None or not self.log_path.is_file():
            return ""
        lines = self.log_path.read_text(errors="replace").splitlines()[-n:]
        return "\n" + "\n".join(lines) if lines else ""

    def stop(self, timeout_s: float = 20.0) -> int | None:
        proc = self.proc
        if proc is None:
            return None
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)  # what Ctrl-C does: `up` stops its API, workers and redis
            try:
                proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                proc.terminate()
                try:
                    proc.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    os.killpg(proc.pid, signal.SIGKILL)  # the session we started: `up` and its children
                    proc.wait(timeout=5)
        if self._log is not None:
            self._log.close()
            self._log = None
        return proc.returncode

    def __enter__(self) -> ServiceProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def shipped_predictor(scenario: str = "highway") -> str:
    """The best predictor shipped for the scenario: MEATP when its ONNX and calibration are there, else CV."""
    for name in ("meatp", "cv"):
        folder = artifacts_dir()  # the service the demo starts reads the same variable
        model_ok = name == "cv" or any((folder / f"{scenario}-{name}{ext}").is_file()
                                       for ext in (".h1.onnx", ".onnx"))
        if model_ok and (folder / f"{scenario}-{name}.detector.json").is_file():
            return name
    return "meatp"  # nothing shipped: the service's /readyz says what is missing


def demo_env() -> dict[str, str]:
    return {
        "HVWATCH_CAV_TOKENS": DEMO_CAV_TOKEN,
        "HVWATCH_SUBSCRIBER_TOKENS": DEMO_SUB_TOKEN,
        "HVWATCH_MAX_CLOCK_SKEW_S": "0",
        "HVWATCH_DUE_GRACE_MS": "500",
        "HVWATCH_SCENARIO": "highway",
        "HVWATCH_PREDICTOR": shipped_predictor("highway"),
        "HVWATCH_DETECTOR": "cusum",
        "HVWATCH_NOISE_LEVEL": "0",
    }


def _stop_on_terminal_signals() -> None:
    """SIGTERM and SIGHUP unwind the demo as Ctrl-C does (its `finally` stops the service), exiting
    143 or 129; a second aborts the stop as a second Ctrl-C does (`up`, told to stop already, also
    gets the kernel's SIGTERM when the demo exits), but a SIGHUP never does: a closed terminal sends
    it twice (the shell's, then the kernel's when the shell exits). After a SIGHUP the hung-up
    terminal's stdout and stderr write to /dev/null, where a print would else raise while the
    service stops. A signal that whoever started the demo ignores (`nohup`) stays ignored."""
    from loadtest.client import _say, detach_hung_up_terminal

    stopping = False

    def on_signal(signum: int, _frame: Any) -> None:
        nonlocal stopping
        if signum == signal.SIGHUP:
            detach_hung_up_terminal()
            if stopping:
                return
        elif stopping:
            raise SystemExit(128 + signum)
        stopping = True
        _say(f"demo: {signal.Signals(signum).name}: stopping the service")
        raise SystemExit(128 + signum)  # BaseException: the event loop passes it on, as a Ctrl-C

    for sig in (signal.SIGTERM, signal.SIGHUP):
        if signal.getsignal(sig) is not signal.SIG_IGN:
            signal.signal(sig, on_signal)


def main(argv: list[str] | None = None) -> int:
    from services.cli import SUMO_MAX_SEED, _int_in, _out_file, _positive_float  # the CLI's own checks

    parser = argparse.ArgumentParser(prog="python -m loadtest.demo", description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=_positive_float(), default=DEFAULT_MINUTES,
                        help="simulated minutes")
    parser.add_argument("--seed", type=_int_in(0, SUMO_MAX_SEED), default=0)
    parser.add_argument("--json", type=_out_file, default=str(REPORTS_DIR / "demo.json"))
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    if shutil.which("redis-server") is None:
        print("demo: redis-server is not installed (make demo installs it with apt)", file=sys.stderr)
        return 2

    from loadtest.client import LoadConfig, format_summary, live_source, run_load
    from loadtest.scenarios import builtin_world, repo_label
    from services.host import reference_work_ms

    _stop_on_terminal_signals()
    env = demo_env()
    os.environ.update(env)  # the client reads the same settings (alpha for the report)
    t0 = time.monotonic()
    host_speed_ms = {"start": reference_work_ms()}  # the host's speed beside the figures (services.host)
    log_path = CACHE_DIR / "demo" / "service.log"
    print(f"demo: starting `hvwatch up` (embedded redis, API, 1 worker; "
          f"predictor {env['HVWATCH_PREDICTOR']}, "
          f"detector cusum); log in {log_path}")
    service = ServiceProcess(env=env, log_path=log_path)
    try:
        service.start()
        ready = service.wait_ready()
        print(f"demo: service ready at {service.url} ({ready.get('detail', '')}) "
              f"after {time.monotonic() - t0:.1f} s")
        print(f"demo: highway, {args.minutes:g} simulated minutes, seed {args.seed}, every CAV posting "
              "its share each 0.1 s of simulated time, as fast as the service takes them")
        world = builtin_world("highway")
        source = live_source(world, args.minutes, args.seed)
        cfg = LoadConfig(url=service.url, cav_token=DEMO_CAV_TOKEN, sub_token=DEMO_SUB_TOKEN, rate="max",
                         noise_level=0, gateway=False, progress=not args.quiet)
        report = run_load(source, cfg)
    except KeyboardInterrupt:
        print("demo: interrupted, stopping the service", file=sys.stderr)
        return 130
    except RuntimeError as exc:
        print(f"demo: error: {exc}", file=sys.stderr)
        return 1
    finally:
        code = service.stop()
        print(f"demo: service stopped (exit status {code})")
    out = Path(args.json)
    report["demo_wall_s"] = round(time.monotonic() - t0, 1)
    report["machine"] = {"reference_work_ms": {**host_speed_ms, "end": reference_work_ms()}}
    write_json(out, report)
    print("\nhvwatch demo: highway load test against the live service\n")
    print(format_summary(report))
    print(f"\nfull report: {repo_label(out)} "
          f"({report['demo_wall_s']:.0f} s in all)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
