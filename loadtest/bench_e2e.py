"""`hvwatch bench-e2e`: the largest number of targets one machine tracks at 10 Hz, end to end.

Everything runs here together, over loopback: `hvwatch up` (its own redis-server, the API, the
worker(s)) and this client. The load is real shares through the real HTTP API: replicas of a
recorded highway run (`loadtest.replay`, each copy 12 km from the next, on region tiles of its own), the
CAVs' perception applied per step (noise level 0), posted as one `POST /v1/shares:batch` per replica
and step (a roadside gateway per road: per-CAV requests would make the HTTP stack, not the pipeline,
the thing measured; the observations are the same). Open loop at 10 Hz (`rate=realtime`). A region's
step arrives whole in one request, so the service runs with `HVWATCH_DUE_GRACE_MS=10` (a region step
is processed 10 ms after it arrived rather than the default 30 ms meant for per-CAV requests).

Each level of the ramp (more replicas each time) runs `WARM_S` of history then `MEASURE_S` measured
(`--measure-s`), on fresh replica ids and regions, and records:
- `targets`: HVs observed per step (mean over the measured steps): targets the service tracks;
- `p99_processed_ms`: an estimate of the p99 observation-to-processed latency: the client's p99
  request time (send to 202: the observations are stored) plus the worker's p99
  first-observation-to-commit (`hvwatch_worker_obs_to_commit_seconds`, upper bucket edge); no bound
  (a sum of p99s is not the p99 of the sum, and the WebSocket delivery is not in it);
- `p99_alarm_ms`: the client's observation-to-alarm p99 over the level's alarms (from the step's due
  time, so time a request waited in the client counts, to arrival over WebSocket), with its count;
- `lost_updates`: region steps posted minus region steps the workers processed
  (`hvwatch_worker_region_steps`) plus those they skipped as late (`hvwatch_worker_late_steps`:
  a later step of the region was already committed) and those they committed undetected
  (`hvwatch_worker_shed_steps`, `hvwatch_worker_expired_steps`), after the level drained;
- CPU: per process (API, worker(s), redis-server, client) and the whole machine, from /proc, over
  the loaded window (the first measured step's due time to the last reply: `LoadConfig.on_step`).
A level passes when its p99 latency is at most 100 ms: the measured observation-to-alarm p99 when
the level has at least `MIN_ALARMS` alarms, else the observation-to-processed estimate;
and nothing is lost, no request failed, and the client kept its schedule (send lateness p99 at most
50 ms). `max_targets` is the most targets of a passing level below which no level failed
(`sustained_answer`; `max_passing_targets` is the largest pass at all, `censored` says the largest
level tried passed). A level overloaded by less than a few % can pass: its backlog grows by too
little within `MEASURE_S` to show (lengthen `--measure-s` near the answer). The ramp stops after two
failing levels in a row; the levels between the largest passing one and the failing one above it are then
bisected, one replica apart at the end (`next_replicas`); all within the time budget. A first
SIGINT, SIGTERM or SIGHUP (the terminal closed) ends the ramp after the level being run, and the
report of the levels run is written (`stopped_early`, as when the budget ends it; exit 130, 143 or
129); a second aborts (a SIGHUP never does: `loadtest.client.StopRequest`). The JSON and the PNG are
each written whole or not at all (`services.files.write_atomic`), and `hvwatch up` stops when
bench-e2e dies however it dies (`loadtest.demo.ServiceProcess`).
"""

from __future__ import annotations

import io
import math
import os
import re
import sys
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import orjson

from api.schemas import STEP_S
from loadtest.client import (
    LoadConfig,
    MessageBuilder,
    PreparedStep,
    RawRun,
    StopRequest,
    Timeline,
    _drive,
    event_loop_runner,
    exit_status,
    grid_start_t,
    grid_step,
    latency_summary_ms,
    replica_group,
    share_t,
)
from loadtest.demo import ServiceProcess, shipped_predictor
from loadtest.replay import ReplicatedRun
from loadtest.scenarios import repo_label
from services.files import write_atomic, write_json
from services.host import reference_work_ms, scheduling_jitter_ms
from services.paths import CACHE_DIR, REPORTS_DIR

RUN_DIR = CACHE_DIR / "loadtest" / "bench-highway-seed0"
RUN_MINUTES = 2.0
FIRST_STEP = 600  # the road fills during the first ~40 s: replay from 60 s on
WARM_S = 3.5  # 3 s of history before the detector runs, plus the horizon
MEASURE_S = 15.0
TARGET_RAMP = (100, 200, 300, 500, 750, 1000, 1500, 2000, 2500, 3000, 4000, 5000, 6000, 8000)
LATENCY_LIMIT_MS = 100.0
LATENESS_LIMIT_MS = 50.0
MIN_ALARMS = 50
BUDGET_S = 540.0
DUE_GRACE_MS = 10
MAX_CONSECUTIVE_FAILURES = 2
BENCH_CAV_TOKEN = "bench-cav-token"
BENCH_SUB_TOKEN = "bench-subscriber-token"


# ---------------------------------------------------------------------------------------------
# /proc and /metrics readers (psutil is not installed)


def _clock_ticks() -> int:
    return os.sysconf("SC_CLK_TCK")


def proc_cpu_s(pid: int) -> float | None:
    """utime + stime of a process, seconds (None when it is gone)."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2:].split()
    return (int(fields[11]) + int(fields[12])) / _clock_ticks()


def machine_cpu_s() -> tuple[float, float]:
    """(busy, total) CPU seconds of the whole machine since boot, over all cores."""
    parts = Path("/proc/stat").read_text().splitlines()[0].split()[1:]
    values = [int(v) for v in parts]
    idle = values[3] + (values[4] if len(values) > 4 else 0)
    total = sum(values[:8])
    return (total - idle) / _clock_ticks(), total / _clock_ticks()


def process_tree(root: int) -> dict[int, str]:
    """pid -> short role name for `root` and all its descendants (api, worker, redis, up)."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            text = (entry / "stat").read_text()
        except OSError:
            continue
        ppid = int(text[text.rindex(")") + 2:].split()[1])
        children.setdefault(ppid, []).append(int(entry.name))
    out: dict[int, str] = {}
    todo = [root]
    while todo:
        pid = todo.pop()
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        out[pid] = _role(cmd)
        todo.extend(children.get(pid, []))
    return out


def _role(cmdline: str) -> str:
    if "redis-server" in cmdline:
        return "redis"
    for role in ("worker", "api", "up"):
        if re.search(rf"\b{role}\b", cmdline):
            return role
    return "other"


def parse_prometheus(text: str) -> dict[str, float]:
    """`name{labels}` -> value for every sample line (labels kept verbatim, sorted as exposed)."""
    out: dict[str, float] = {}
    for line in text.splitlines():
        if not line or line.startswith("#"):
            continue
        key, _, value = line.rpartition(" ")
        try:
            out[key] = float(value)
        except ValueError:
            continue
    return out


def metric_total(samples: dict[str, float], name: str) -> float:
    """Sum of a metric over its labels (a counter's `_total` suffix accepted)."""
    total = 0.0
    for key, value in samples.items():
        base = key.split("{", 1)[0]
        if base in (name, f"{name}_total"):
            total += value
    return total


def histogram_buckets(samples: dict[str, float], name: str) -> list[tuple[float, float]]:
    """Cumulative (upper edge, count) of a histogram, edges ascending (+Inf last)."""
    out = []
    for key, value in samples.items():
        if key.startswith(f"{name}_bucket{{"):
            m = re.search(r'le="([^"]+)"', key)
            if m:
                out.append((math.inf if m.group(1) == "+Inf" else float(m.group(1)), value))
    return sorted(out)


def histogram_quantile_upper(before: list[tuple[float, float]], after: list[tuple[float, float]],
                             q: float) -> tuple[float | None, int]:
    """Upper bucket edge holding the q-quantile of the observations between two scrapes, and their count."""
    prev = dict(before)
    delta = [(le, count - prev.get(le, 0.0)) for le, count in after]
    if not delta or delta[-1][1] <= 0:
        return None, 0
    n = delta[-1][1]
    for le, cum in delta:
        if cum >= q * n - 1e-9:
            return le, int(n)
    return math.inf, int(n)


# ---------------------------------------------------------------------------------------------
# one level


@dataclass
class Level:
    replicas: int
    first_replica: int
    steps: list[PreparedStep]
    targets_per_step: float
    region_steps: int
    observations: int
    build_s: float


def recorded_run() -> Path:
    if not (RUN_DIR / "meta.json").is_file():
        from loadtest.scenarios import builtin_world
        from loadtest.simulate import simulate

        print(f"bench-e2e: recording a {RUN_MINUTES:g}-minute highway run into {RUN_DIR}")
        simulate(builtin_world("highway"), RUN_MINUTES, 0, RUN_DIR)
    return RUN_DIR


def run_columns(path: Path) -> tuple[dict[str, np.ndarray], dict]:
    from loadtest.simulate import load_run

    run = load_run(path)
    columns = {"step": run.step, "vid": run.vid, "x_m": run.x_m, "y_m": run.y_m, "lon": run.lon,
               "lat": run.lat, "speed_mps": run.speed_mps, "lane": run.lane, "edge": run.edge,
               "heading_rad": run.heading_rad, "kind": run.kind, "switched": run.switched}
    return columns, run.meta


def hvs_per_replica(columns: dict[str, np.ndarray], first_step: int, n_steps: int) -> float:
    sel = (columns["step"] >= first_step) & (columns["step"] < first_step + n_steps) & (columns["kind"] != 2)
    return float(sel.sum()) / n_steps


def build_level(columns: dict[str, np.ndarray], meta: dict, replicas: int, first_replica: int,
                n_steps: int, region_deg: float) -> tuple[Level, Timeline]:
    """All requests of a level, built before it is sent (the client's CPU then only sends)."""
    from services.keys import region_of

    t0 = time.perf_counter()
    window = (columns["step"] >= FIRST_STEP) & (columns["step"] < FIRST_STEP + n_steps)
    cols = {k: v[window] for k, v in columns.items()}
    rep = ReplicatedRun(cols, float(meta["origin_lon"]), float(meta["origin_lat"]), replicas,
                        first_replica=first_replica)
    builder = MessageBuilder(0, rep.origin_lon, rep.origin_lat, gateway=True, group_of=replica_group)
    timeline = Timeline(start_t=grid_start_t(time.time(), lead_s=0.0))
    steps: list[PreparedStep] = []
    targets: list[int] = []
    region_steps: set[tuple[str, int]] = set()
    n_obs = 0
    for i, truth in enumerate(rep):
        t = share_t(timeline.start_t, i)
        requests = builder.build(truth, t)
        hv = truth.kind != 2
        steps.append(PreparedStep(truth.step, truth.vid[hv].tolist(), truth.kind[hv].tolist(), requests))
        targets.append(len({tg for r in requests for tg in r.targets}))
        s = grid_step(t)
        for r in requests:
            n_obs += r.n_observations
            for msg in orjson.loads(r.body)["messages"]:
                region_steps.add((region_of(msg["own"]["lat"], msg["own"]["lon"], region_deg), s))
                for o in msg["sensed"]:
                    region_steps.add((region_of(o["lat"], o["lon"], region_deg), s))
    warm = int(round(WARM_S / STEP_S))
    level = Level(replicas=replicas, first_replica=first_replica, steps=steps,
                  targets_per_step=float(np.mean(targets[warm:])) if len(targets) > warm else 0.0,
                  region_steps=len(region_steps), observations=n_obs, build_s=time.perf_counter() - t0)
    return level, timeline


def scrape(url: str) -> dict[str, float]:
    import httpx

    resp = httpx.get(f"{url}/metrics", timeout=10.0)
    resp.raise_for_status()
    return parse_prometheus(resp.text)


def wait_idle(url: str, timeout_s: float = 20.0) -> bool:
    """Until every due stream has no lag and nothing pending (the workers caught up)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        s = scrape(url)
        if metric_total(s, "hvwatch_stream_lag") == 0 and metric_total(s, "hvwatch_stream_pending") == 0:
            return True
        time.sleep(0.2)
    return False


def cpu_snapshot(pids: dict[int, str]) -> tuple[dict[str, float], tuple[float, float], float]:
    per_role: Counter = Counter()
    for pid, role in pids.items():
        value = proc_cpu_s(pid)
        if value is not None:
            per_role[role] += value
    per_role["client"] = proc_cpu_s(os.getpid()) or 0.0
    return dict(per_role), machine_cpu_s(), time.monotonic()


def cpu_delta(before: tuple, after: tuple) -> dict[str, float]:
    roles_b, (busy_b, total_b), t_b = before
    roles_a, (busy_a, total_a), t_a = after
    wall = max(t_a - t_b, 1e-9)
    cores = os.cpu_count() or 1
    out = {f"{role}_cores": round((roles_a.get(role, 0.0) - roles_b.get(role, 0.0)) / wall, 3)
           for role in sorted(set(roles_a) | set(roles_b)) if role != "up"}
    out["machine_busy_frac"] = round((busy_a - busy_b) / max(total_a - total_b, 1e-9), 3)
    out["machine_cores"] = cores
    return out


def run_level(service: ServiceProcess, level: Level, timeline: Timeline) -> dict[str, Any]:
    assert service.proc is not None
    pids = process_tree(service.proc.pid)
    warm = int(round(WARM_S / STEP_S))
    cpu: dict[str, Any] = {}

    def bracket_cpu(i: int) -> None:
        # the CPU of the loaded window only: from the first measured step's due time to the last
        # request's reply (not the warm-up, whose targets have no history yet, nor the drain)
        if i == warm:
            cpu["start"] = cpu_snapshot(pids)
        elif i == len(level.steps):
            cpu["end"] = cpu_snapshot(pids)

    cfg = LoadConfig(url=service.url, cav_token=BENCH_CAV_TOKEN, sub_token=BENCH_SUB_TOKEN, rate="realtime",
                     gateway=True, connections=64, drain_timeout_s=15.0, quiet_s=0.5, progress=False,
                     on_step=bracket_cpu)
    before = scrape(service.url)
    raw: RawRun = event_loop_runner()(_drive(cfg, level.steps, len(level.steps), timeline))
    idle = wait_idle(service.url)
    after = scrape(service.url)
    sent = np.asarray(raw.req_sent)
    done = np.asarray(raw.req_done)
    due = np.asarray(raw.req_due)
    status = np.asarray(raw.req_status)
    start_step = grid_step(raw.start_t)
    alarm_lat, stages = [], []
    for a in raw.alarms.unique():
        i = a.grid_step - start_step
        if warm <= i < raw.n_steps_sent:
            due_s = raw.step_due[i]  # the observation's time: client-side waiting counts (no omission)
            alarm_lat.append(a.arrival_wall_s - due_s)
            # one host, one wall clock: the service's own stamps split the latency
            stages.append((a.obs_ms / 1e3 - due_s, (a.emitted_ms - a.obs_ms) / 1e3,
                           a.arrival_wall_s - a.emitted_ms / 1e3))
    stage_ms = np.asarray(stages).reshape(-1, 3)
    request_ms = latency_summary_ms(done - sent)
    lateness = latency_summary_ms(sent - due)
    name = "hvwatch_worker_obs_to_commit_seconds"
    commit_p99_s, n_commits = histogram_quantile_upper(histogram_buckets(before, name),
                                                       histogram_buckets(after, name), 0.99)
    def delta(metric: str) -> float:
        return metric_total(after, metric) - metric_total(before, metric)

    processed = delta("hvwatch_worker_region_steps")
    late = delta("hvwatch_worker_late_steps")
    # steps committed without detection: shed (HVWATCH_WORKER_MAX_LAG_S) or seen after their raw data expired
    undetected = delta("hvwatch_worker_shed_steps") + delta("hvwatch_worker_expired_steps")
    alarms = latency_summary_ms(np.asarray(alarm_lat))
    p99_processed_ms = (None if commit_p99_s is None or request_ms["p99_ms"] is None
                        else request_ms["p99_ms"] + commit_p99_s * 1e3)
    errors = int(np.sum(status != 202))  # transport errors are status 0: counted once
    # a step whose due entry came after a later step of its region was committed is skipped (late):
    # its observations never reached the detector, so it counts as lost too
    lost = level.region_steps - int(round(processed)) + int(round(late)) + int(round(undetected))
    reasons = []
    if alarms["n"] >= MIN_ALARMS:  # measured end to end: the criterion
        criterion = "p99_alarm_ms"
        if alarms["p99_ms"] > LATENCY_LIMIT_MS:
            reasons.append(f"p99 observation-to-alarm {alarms['p99_ms']} ms > {LATENCY_LIMIT_MS:g}")
    else:  # too few alarms to measure: the estimate decides
        criterion = "p99_processed_ms"
        if p99_processed_ms is None or p99_processed_ms > LATENCY_LIMIT_MS:
            reasons.append(
                f"p99 observation-to-processed estimate {p99_processed_ms} ms > {LATENCY_LIMIT_MS:g}")
    if lost != 0:
        reasons.append(f"{lost} region steps not processed")
    if errors:
        reasons.append(f"{errors} failed requests")
    if raw.rate_limited:  # refused inside 202 batches: the service's per-CAV limit is on
        reasons.append(f"{raw.rate_limited} messages rate-limited (HVWATCH_CAV_MAX_MESSAGES_PER_S)")
    if lateness["p99_ms"] is not None and lateness["p99_ms"] > LATENESS_LIMIT_MS:
        reasons.append(f"client behind schedule (lateness p99 {lateness['p99_ms']} ms)")
    if not idle:
        reasons.append("workers did not catch up within 20 s")
    return {
        "replicas": level.replicas,
        "targets": round(level.targets_per_step, 1),
        "observations_per_s": round(level.observations / (len(level.steps) * STEP_S), 1),
        "requests": int(status.size),
        "region_steps_posted": level.region_steps,
        "region_steps_processed": int(round(processed)),
        "lost_updates": lost,
        "late_steps": int(round(late)),
        "p99_processed_ms": None if p99_processed_ms is None else round(p99_processed_ms, 1),
        "commit_p99_upper_ms": None if commit_p99_s is None else commit_p99_s * 1e3,
        "commits": n_commits,
        "request_ms": request_ms,
        "lateness_ms": lateness,
        "obs_to_alarm_ms": alarms,
        # where an alarm's time goes: due -> its region step stored (client queue + the API), stored ->
        # committed with its alarm (due grace, queue, fusion, detector: the worker), committed ->
        # received over the WebSocket (the API's fan-out)
        "alarm_stages_ms": {stage: latency_summary_ms(stage_ms[:, k])
                            for k, stage in enumerate(("ingest", "worker", "delivery"))},
        "http_errors": errors,
        "error_samples": raw.error_samples[:3],
        "cpu": cpu_delta(cpu["start"], cpu["end"]),
        "build_s": round(level.build_s, 2),
        "latency_criterion": criterion,
        "pass": not reasons,
        "reasons": reasons,
    }


# ---------------------------------------------------------------------------------------------
# the ramp


def cpu_projection(levels: list[dict[str, Any]], cores: int) -> dict[str, float] | None:
    """The stack's CPU per target and the most targets the machine's cores could carry at all.

    A least-squares line through the origin of the stack's cores (API + worker(s) + Redis + client,
    from /proc) against targets over the levels run; `targets_at_all_cores` is where that line
    reaches every core of the machine: an upper bound on `max_targets` whatever the latency, since
    the load is linear in the targets (each brings its own observations, windows and inference)."""
    def stack_cores(cpu: dict[str, float]) -> float:
        return sum(v for k, v in cpu.items() if k.endswith("_cores") and k != "machine_cores")

    points = [(lv["targets"], stack_cores(lv["cpu"])) for lv in levels if lv.get("targets")]
    if not points:
        return None
    slope = sum(t * c for t, c in points) / sum(t * t for t, _ in points)  # cores per target
    return {"stack_cores_per_1000_targets": round(1000 * slope, 3),
            "targets_at_all_cores": round(cores / slope) if slope > 0 else None,
            "levels": len(points)}


def ramp_signals() -> StopRequest:
    """The first SIGINT, SIGTERM or SIGHUP ends the ramp after the level being run (its figures and the
    report of every level run are kept: minutes of measurement), or is only noted while the stack stops
    and the report is written; a second aborts as the signal would, a SIGHUP excepted
    (`loadtest.client.StopRequest`; the runner of each level's event loop replaces only the default
    SIGINT handler, so it stays)."""
    return StopRequest(program="bench-e2e", notices={
        "sending": "the ramp stops after the level being run; the report of the levels run is written"})


def sustained_answer(levels: list[dict[str, Any]]) -> dict[str, Any]:
    """`max_targets`: the most targets of a passing level below which every level passed (a lucky
    pass above a failure is no answer on a shared machine); also the largest passing level at all,
    and whether the answer is censored (the largest level tried passed: more might pass too)."""
    ordered = sorted(levels, key=lambda lv: lv["targets"])
    answer = 0
    for lv in ordered:
        if not lv["pass"]:
            break
        answer = int(lv["targets"])
    passing = [int(lv["targets"]) for lv in ordered if lv["pass"]]
    return {"max_targets": answer, "max_passing_targets": max(passing, default=0),
            "censored": bool(ordered) and bool(ordered[-1]["pass"])}


def next_replicas(ramp: list[int], tried: dict[int, bool]) -> int | None:
    """The next level's replica count, or None when the search is over.

    Up the coarse `ramp` (replica counts, increasing) until two levels in a row fail; then bisect
    between the largest passing level and the smallest failing one above it, one level at a time, so
    that `max_targets` is known to one replica (~60 targets) rather than to a ramp step (up to 50 %).
    `tried` maps the replica counts run so far to pass/fail."""
    failures = 0
    for replicas in ramp:
        if replicas not in tried:
            return replicas
        failures = 0 if tried[replicas] else failures + 1
        if failures >= MAX_CONSECUTIVE_FAILURES:  # one failure may be a hiccup of a shared machine
            break
    passing = [r for r, ok in tried.items() if ok]
    if not passing:
        return None
    lo = max(passing)
    above = [r for r, ok in tried.items() if not ok and r > lo]
    if not above:
        return None
    hi = min(above)
    return (lo + hi) // 2 if hi - lo > 1 else None


def output_paths(args: Any) -> tuple[Path, Path]:
    """(JSON, PNG) of a run: the PNG goes beside the JSON unless given (a run written elsewhere
    never overwrites the shipped curve)."""
    json_path = Path(getattr(args, "json", None) or REPORTS_DIR / "bench-e2e.json")
    png = getattr(args, "png", None)
    return json_path, Path(png) if png else json_path.with_suffix(".png")


def plot(levels: list[dict[str, Any]], max_targets: int | None, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    levels = sorted(levels, key=lambda lv: lv["targets"])  # the bisection runs them out of order
    x = [lv["targets"] for lv in levels]
    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    ax.plot(x, [lv["p99_processed_ms"] or np.nan for lv in levels], "o-", label="p99 obs→processed (bound)")
    ax.plot(x, [lv["obs_to_alarm_ms"]["p99_ms"] or np.nan for lv in levels], "s--", label="p99 obs→alarm")
    ax.axhline(LATENCY_LIMIT_MS, color="grey", lw=0.8, ls=":")
    ax.set_yscale("log")
    ax.set_xlabel("targets tracked at 10 Hz")
    ax.set_ylabel("p99 latency (ms, log scale; dotted: 100 ms)")
    ax2 = ax.twinx()
    ax2.plot(x, [100 * lv["cpu"]["machine_busy_frac"] for lv in levels], "^-", color="tab:red", alpha=0.6,
             label="machine CPU busy")
    ax2.set_ylabel("machine CPU busy (%)", color="tab:red")
    ax2.set_ylim(0, 105)
    title = f"hvwatch end to end on {os.cpu_count()} cores"
    if max_targets:
        ax.axvline(max_targets, color="tab:green", lw=0.8)
        title += f": max {max_targets} targets"
    ax.set_title(title)
    lines = ax.get_legend_handles_labels()[0] + ax2.get_legend_handles_labels()[0]
    labels = ax.get_legend_handles_labels()[1] + ax2.get_legend_handles_labels()[1]
    ax.legend(lines, labels, loc="upper left", fontsize=8)
    fig.tight_layout()
    # rendered in memory, then renamed into place whole: an interrupted run (a second signal, a full
    # disk) leaves the previous curve, never a truncated PNG beside its new JSON
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120)
    plt.close(fig)
    write_atomic(png, buf.getvalue())


def run(args: Any) -> int:
    from services.settings import load_settings

    t_start = time.monotonic()
    load_at_start = os.getloadavg()
    budget_s = float(getattr(args, "budget_s", None) or BUDGET_S)
    workers = int(getattr(args, "workers", None) or 1)
    ramp = tuple(getattr(args, "targets", None) or TARGET_RAMP)
    columns, meta = run_columns(recorded_run())
    measure_s = float(getattr(args, "measure_s", None) or MEASURE_S)  # the recorded run holds 60 s
    n_steps = int(round((WARM_S + measure_s) / STEP_S))
    per_replica = hvs_per_replica(columns, FIRST_STEP, n_steps)
    env = {"HVWATCH_CAV_TOKENS": BENCH_CAV_TOKEN, "HVWATCH_SUBSCRIBER_TOKENS": BENCH_SUB_TOKEN,
           "HVWATCH_MAX_CLOCK_SKEW_S": "0", "HVWATCH_SCENARIO": "highway", "HVWATCH_NOISE_LEVEL": "0",
           "HVWATCH_PREDICTOR": shipped_predictor("highway"), "HVWATCH_DETECTOR": "cusum",
           # a gateway posts a region's whole step in one request: it is complete on arrival
           "HVWATCH_DUE_GRACE_MS": str(DUE_GRACE_MS)}
    region_deg = load_settings().region_deg
    levels: list[dict[str, Any]] = []
    log = CACHE_DIR / "bench-e2e" / "service.log"
    print(f"bench-e2e: {per_replica:.0f} HVs per replica of {RUN_DIR.name}; starting `hvwatch up` "
          f"({workers} worker(s)); log in {log}")
    jitter = scheduling_jitter_ms()
    work_ms = reference_work_ms()
    print(f"bench-e2e: scheduling jitter of an idle process (5 ms sleeps): p99 {jitter['p99_ms']} ms, "
          f"max {jitter['max_ms']} ms; reference work {work_ms} ms (services.host: lower is a faster host)")
    # from here to the report's last byte: a first signal ends the ramp after the level being run
    # (or is only noted while the stack stops and the report is written); a second aborts
    with ramp_signals().python_handlers() as signals:
        next_replica = 0
        ramp_replicas = sorted({max(1, int(math.ceil(target / per_replica))) for target in ramp})
        tried: dict[int, bool] = {}
        stopped_early: str | None = None  # "budget", or the signal that stopped the ramp
        with ServiceProcess(workers=workers, env=env, log_path=log) as service:
            service.wait_ready()
            while (replicas := next_replicas(ramp_replicas, tried)) is not None:
                elapsed = time.monotonic() - t_start
                estimate = (WARM_S + measure_s) + 10 + replicas * 0.4
                if signals.signal:
                    stopped_early = signals.signal
                    break
                if elapsed + estimate > budget_s:
                    print(f"bench-e2e: time budget reached ({elapsed:.0f} s), stopping the ramp")
                    stopped_early = "budget"
                    break
                level, timeline = build_level(columns, meta, replicas, next_replica, n_steps, region_deg)
                next_replica += replicas
                result = run_level(service, level, timeline)
                levels.append(result)
                tried[replicas] = bool(result["pass"])
                verdict = "pass" if result["pass"] else "FAIL: " + "; ".join(result["reasons"])
                print(f"  {result['targets']:7.0f} targets ({replicas} replicas): p99 processed "
                      f"{result['p99_processed_ms']} ms, p99 alarm {result['obs_to_alarm_ms']['p99_ms']} ms "
                      f"(n={result['obs_to_alarm_ms']['n']}), lost {result['lost_updates']}, "
                      f"CPU {100 * result['cpu']['machine_busy_frac']:.0f} %: {verdict}")
        if not levels and signals.signal:  # stopped before any level: nothing to write
            print(f"bench-e2e: {signals.signal} before any level was measured; nothing written",
                  file=sys.stderr)
            return exit_status(signals.signal)
        if not levels:  # nothing measured: an empty report must not replace the last real one
            from services.cli import CliError

            raise CliError(f"--budget-s: {budget_s:g} s is too short for one level (about "
                           f"{WARM_S + measure_s + 10:.0f} s each after start-up); nothing written")
        work_ms_at_end = reference_work_ms()
        answer = sustained_answer(levels)
        max_targets = answer["max_targets"]
        report = {
            **answer,
            # the ramp cut short (its time budget, or a signal): the answer is of the levels run
            "stopped_early": stopped_early,
            "goal_targets": 2000,
            "criteria": {"p99_latency_ms": LATENCY_LIMIT_MS, "lost_updates": 0,
                         "lateness_p99_ms": LATENESS_LIMIT_MS, "min_alarms_for_alarm_p99": MIN_ALARMS},
            "machine": {"cores": os.cpu_count(), "workers": workers, "scheduling_jitter": jitter,
                        "reference_work_ms": {"start": work_ms, "end": work_ms_at_end},
                        "load_average_at_start": [round(x, 2) for x in load_at_start]},
            "service": {"predictor": env["HVWATCH_PREDICTOR"], "detector": "cusum"},
            "load": {"run": repo_label(RUN_DIR),
                     "first_step": FIRST_STEP, "warm_s": WARM_S,
                     "measure_s": measure_s, "hvs_per_replica": round(per_replica, 1),
                     "mode": "gateway batch per replica",
                     "rate": "realtime 10 Hz, open loop", "noise_level": 0},
            "levels": levels,
            "cpu_projection": cpu_projection(levels, os.cpu_count() or 1),
            "wall_s": round(time.monotonic() - t_start, 1),
        }
        json_path, png_path = output_paths(args)
        write_json(json_path, report)
        plot(levels, max_targets, png_path)
        projection = report["cpu_projection"]
        if projection:
            print(f"bench-e2e: the stack uses {projection['stack_cores_per_1000_targets']} cores per "
                  f"1,000 targets: all {os.cpu_count()} cores would carry at most "
                  f"{projection['targets_at_all_cores']}")
        print(f"bench-e2e: max_targets {max_targets} (goal 2000) -> {json_path}, {png_path}"
              + (f" (the ramp stopped early: {stopped_early})" if stopped_early else ""))
        if stopped_early not in (None, "budget"):  # a signal's name: SIGINT, SIGTERM or SIGHUP
            return exit_status(stopped_early)
        return 0

