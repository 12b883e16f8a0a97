"""Load-test client: time mapping, pacing, statistics, alarm bookkeeping, and the bodies it sends."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from api.schemas import ShareBatch, ShareMessage
from loadtest.client import (
    AlarmLog,
    LoadConfig,
    MessageBuilder,
    ObservationClock,
    Pacer,
    RawRun,
    ReceivedAlarm,
    StepSource,
    format_summary,
    grid_start_t,
    grid_step,
    latency_summary_ms,
    read_frame,
    replica_group,
    scoring_population,
    share_t,
    stream_id_key,
    summarise,
)
from loadtest.replay import ReplicatedRun
from services.geo import local_m_to_lonlat, lonlat_to_local_m

LON0, LAT0 = -72.2540, 41.8077


def test_share_times_sit_on_the_service_grid() -> None:
    start = grid_start_t(1765600000.1234)
    assert start >= 1765600000.1234 + 0.5 and abs(start * 10 - round(start * 10)) < 1e-6
    s0 = grid_step(start)
    for i in range(0, 40_000, 7):  # over an hour of steps: never off by one
        assert grid_step(share_t(start, i)) == s0 + i


def test_pacer_realtime_is_a_fixed_schedule_and_max_follows_acks() -> None:
    rt = Pacer("realtime", 100.0)
    assert rt.due_wall_s(0, None) == 100.0
    assert rt.due_wall_s(25, 107.0) == pytest.approx(102.5)  # replies never move the schedule
    assert not rt.waits_for_acks
    mx = Pacer("max", 100.0)
    assert mx.due_wall_s(0, None) == 100.0 and mx.due_wall_s(5, 100.37) == 100.37 and mx.waits_for_acks
    with pytest.raises(ValueError):
        Pacer("fast", 0.0)


def test_latency_summary() -> None:
    s = latency_summary_ms(np.arange(1, 101) / 1000.0)
    assert s["n"] == 100 and s["max_ms"] == pytest.approx(100.0)
    assert s["p50_ms"] == pytest.approx(50.5) and s["p99_ms"] == pytest.approx(99.01)
    empty = latency_summary_ms([])
    assert empty["n"] == 0 and empty["p99_ms"] is None
    assert latency_summary_ms([np.nan, 0.002])["n"] == 1


def _alarm(aid: str, target: str = "v1", step: int = 10) -> ReceivedAlarm:
    return ReceivedAlarm(aid, target, step, 0.0, 0, 0, 6.9, "cusum")


def test_alarm_log_counts_repeated_ids_and_repeated_steps() -> None:
    log = AlarmLog()
    deliveries = [_alarm("5-0"), _alarm("5-1", "v2"), _alarm("5-0"), _alarm("6-0", "v1", 10),
                  _alarm("4-9", "v3")]
    for a in deliveries:
        log.add(a)
    assert log.deliveries == 5 and log.duplicate_ids == 1
    assert log.duplicate_steps() == 1  # 5-0 and 6-0 both alarm v1 at step 10
    assert log.last_id == "6-0"
    assert [a.alarm_id for a in log.unique()] == ["4-9", "5-0", "5-1", "6-0"]
    assert stream_id_key("10-2") > stream_id_key("9-99")


def test_read_frame_reads_the_schema_frame() -> None:
    frame = json.dumps({"id": "1765600000412-0", "target_id": "r0-v000012", "step": 17656000003,
                        "t": 1765600000.3, "lat": 41.8, "lon": -72.25, "statistic": 7.2, "threshold": 6.91,
                        "detector": "cusum", "predictor": "meatp", "region": "836_-1446",
                        "obs_ms": 1765600000350, "emitted_ms": 1765600000390})
    raw = RawRun(0.0, 0, 0, [])
    a = read_frame(frame, 123.0, raw)
    assert a is not None and a.target_id == "r0-v000012" and a.grid_step == 17656000003
    assert a.emitted_ms - a.obs_ms == 40 and a.arrival_wall_s == 123.0
    assert read_frame("not json", 0.0, raw) is None and read_frame('{"hello": 1}', 0.0, raw) is None


def test_observation_clock_keeps_the_last_send_per_target() -> None:
    clock = ObservationClock()
    clock.record(3, ["a", "b"], 10.0)
    clock.record(3, ["b"], 10.5)
    clock.record(3, ["a"], 10.2)
    assert clock.sent_at(3, "a") == 10.2 and clock.sent_at(3, "b") == 10.5
    assert clock.sent_at(4, "a") is None


def test_summary_measures_latency_from_the_due_time_and_counts_each_failure_once() -> None:
    """A request that waited 300 ms for a free connection: its alarm's latency counts the wait (from
    the step's due time, no coordinated omission), the send-based figure is kept beside it; a
    transport error (status 0) is counted once; a failed read-back leaves `lost` unknown, not 0."""
    start_t = grid_start_t(1_765_600_000.0)
    start = grid_step(start_t)
    raw = RawRun(start_t=start_t, first_sim_step=0, n_steps_sent=2, sim_steps=[0, 1])
    raw.step_due = [100.0, 100.1]
    raw.clock.record(1, ["v1"], 100.4)  # step 1 left 300 ms late
    raw.req_due, raw.req_sent = [100.0, 100.1, 100.1], [100.0, 100.4, 100.4]
    raw.req_done = [100.01, 100.5, 100.5]
    raw.req_status, raw.req_obs = [202, 0, 503], [3, 3, 3]
    raw.transport_errors["ServerDisconnectedError"] += 1
    raw.alarms.add(ReceivedAlarm("5-0", "v1", start + 1, 100.45, 0, 0, 6.9, "cusum"))
    raw.row_counts.update({"v1": 2})
    raw.read_back_ok = False
    source = StepSource(steps=[], n_steps=2, origin_lon=LON0, origin_lat=LAT0, switch_steps=dict)
    report = summarise(raw, source, LoadConfig(rate="realtime"))
    assert report["obs_to_alarm_ms"]["p50_ms"] == pytest.approx(350.0)
    assert report["sent_to_alarm_ms"]["p50_ms"] == pytest.approx(50.0)
    assert report["http_errors"] == {"503": 1}
    assert report["transport_errors"] == {"ServerDisconnectedError": 1}
    (errors_row,) = [r for r in format_summary(report).splitlines() if "HTTP errors" in r]
    assert errors_row.rstrip().endswith(" 2 (503: 1, ServerDisconnectedError: 1)")  # each failure once
    assert report["alarms"]["lost"] is None
    gaps = RawRun(start_t=start_t, first_sim_step=0, n_steps_sent=0, sim_steps=[])
    assert read_frame('{"type": "hello", "gap": true}', 0.0, gaps) is None and gaps.alarm_gaps == 1
    assert read_frame('{"type": "hello", "gap": false}', 0.0, gaps) is None and gaps.alarm_gaps == 1


def test_scoring_population_follows_the_offline_rules() -> None:
    rows = {"n1": 62, "n2": 61, "a1": 40, "a2": 100}
    kinds = {"n1": 0, "n2": 0, "a1": 1, "a2": 1}
    pop = scoring_population(rows, {"a1": 30, "zz": 5}, kinds)
    # n2 too short; a2, designated abnormal, did not switch in the steps sent: neither kind, not scored
    assert pop == {"n1": None, "a1": 30}


def _street_columns() -> dict[str, np.ndarray]:
    """Two steps of a 2-lane road: CAVs c1 (lane 0) and c2 (lane 1), HVs h1..h3."""
    vids = ["c1", "c2", "h1", "h2", "h3"]
    x = np.array([0.0, 5.0, 20.0, 35.0, 200.0])
    y = np.array([0.0, 3.5, 0.0, 3.5, 0.0])
    kind = np.array([2, 2, 0, 1, 0], np.int8)
    step = np.repeat([1, 2], 5).astype(np.int32)
    xs = np.concatenate([x, x + 3.0])
    ys = np.concatenate([y, y])
    lon, lat = local_m_to_lonlat(xs, ys, LON0, LAT0)
    return {"step": step, "vid": np.array(vids * 2, dtype=object), "x_m": xs, "y_m": ys, "lon": lon,
            "lat": lat, "speed_mps": np.full(10, 30.0, np.float32),
            "lane": np.tile(np.array([0, 1, 0, 1, 0], np.int16), 2),
            "edge": np.array(["e"] * 10, dtype=object),
            "heading_rad": np.zeros(10, np.float32), "kind": np.tile(kind, 2), "switched": np.zeros(10, bool)}


def test_per_cav_bodies_are_valid_share_messages_with_the_perceived_hvs() -> None:
    rep = ReplicatedRun(_street_columns(), LON0, LAT0, replicas=1)
    started_us = time.time_ns() // 1000
    builder = MessageBuilder(0, LON0, LAT0, gateway=False)
    t0 = 1765600000.0
    first_seq = None
    for i, truth in enumerate(rep):
        reqs = builder.build(truth, share_t(t0, i))
        assert [r.path for r in reqs] == ["/v1/shares"] * 2  # one per CAV, every step
        msgs = [ShareMessage.model_validate_json(r.body) for r in reqs]
        # a CAV's seqs: one per step from the client's start time in us (a later run never reuses one)
        first_seq = msgs[0].seq if first_seq is None else first_seq
        assert first_seq >= started_us
        assert [m.cav_id for m in msgs] == ["r0-c1", "r0-c2"] and all(m.seq == first_seq + i for m in msgs)
        assert all(grid_step(m.t) == grid_step(t0) + i for m in msgs)
        by_cav = {m.cav_id: m for m in msgs}
        # c1 sees h1 (20 m, own lane leader) and h2 (other lane); h3 is 200 m away: out of range
        assert sorted(o.object_id for o in by_cav["r0-c1"].sensed) == ["r0-h1", "r0-h2"]
        for m, r in zip(msgs, reqs, strict=True):
            assert r.targets == tuple(o.object_id for o in m.sensed) and r.n_observations == 1 + len(m.sensed)
            for o in m.sensed:  # noise level 0: exact positions, back through lon/lat
                row = truth.vid.tolist().index(o.object_id)
                east, north = lonlat_to_local_m(o.lon, o.lat, LON0, LAT0)
                assert abs(east - truth.x_m[row]) < 1e-6 and abs(north - truth.y_m[row]) < 1e-6
            assert (m.own.lat, m.own.lon) == (truth.lat[truth.vid.tolist().index(m.cav_id)],
                                              truth.lon[truth.vid.tolist().index(m.cav_id)])


def test_gateway_batches_one_per_replica_with_noise() -> None:
    rep = ReplicatedRun(_street_columns(), LON0, LAT0, replicas=3)
    builder = MessageBuilder(4, LON0, LAT0, gateway=True, group_of=replica_group)
    reqs = builder.build(rep.step_truth(0), 1765600000.0)
    assert [r.path for r in reqs] == ["/v1/shares:batch"] * 3
    for k, r in enumerate(reqs):
        batch = ShareBatch.model_validate_json(r.body)
        assert {m.cav_id for m in batch.messages} == {f"r{k}-c1", f"r{k}-c2"}
        assert all(o.sd_m == pytest.approx(0.4) for m in batch.messages for o in m.sensed)
    # noise level 4 moves every reported HV (bias 0.6 m per coordinate)
    m = ShareBatch.model_validate_json(reqs[0].body).messages[0]
    truth = rep.step_truth(0)
    for o in m.sensed:
        row = truth.vid.tolist().index(o.object_id)
        east, _ = lonlat_to_local_m(o.lon, o.lat, LON0, LAT0)
        assert abs(east - truth.x_m[row]) > 1e-3


def test_format_summary_shows_the_headline_figures() -> None:
    report = {"simulated_s": 60.0, "send_wall_s": 20.0, "speedup_vs_realtime": 3.0, "rate": "max",
              "mode": "per-cav", "hvs": 120, "requests": 13000, "requests_per_s": 650.0,
              "observations_per_s": 4000.0, "http_errors": {"422": 2}, "transport_errors": {},
              "alarms": {"unique": 9, "duplicate_ids": 0, "duplicate_steps": 0, "lost": 0},
              "detection": {"detected": 7, "n_abnormal": 8, "detection_rate": 0.875, "false_alarms": 1,
                            "fa_abnormal": 0, "fa_normal": 1, "n_normal": 100, "add_samples": 12.5},
              "obs_to_alarm_ms": {"p50_ms": 30.0, "p95_ms": 50.0, "p99_ms": 70.0, "n": 9},
              "lateness_ms": {"p99_ms": 1.0}}
    text = format_summary(report)
    assert "7 of 8" in text and "0.875" in text and "30.0 / 50.0 / 70.0 ms" in text and "HTTP errors" in text


def test_a_replay_can_be_cut_to_its_first_minutes(tmp_path) -> None:
    """`hvwatch loadtest --replay DIR --minutes M` sends the recording's first M minutes (refused
    before, so a soak test had to stop each replay of an hour-long run with a signal)."""
    from loadtest.client import replay_source
    from loadtest.scenarios import builtin_world
    from loadtest.simulate import simulate

    simulate(builtin_world("highway"), 0.2, 5, tmp_path / "run", progress=False)
    whole = replay_source(tmp_path / "run", 2)
    cut = replay_source(tmp_path / "run", 2, minutes=0.05)
    assert whole.n_steps > 100 and len(list(whole.steps)) == whole.n_steps  # (the road fills first)
    assert cut.n_steps == 30 and len(list(cut.steps)) == 30
    assert replay_source(tmp_path / "run", 1, minutes=5.0).n_steps == whole.n_steps  # at most all of it


@pytest.mark.slow
def test_posted_observations_are_the_offline_fused_view(tmp_path) -> None:
    """What the client posts for a replayed run, fused as the service fuses (mean of every report), is
    `observe_run`'s fused view of that run draw for draw: live noise = offline noise."""
    from collections import defaultdict

    import orjson

    from loadtest.client import replay_source
    from loadtest.perception import observe_run
    from loadtest.scenarios import builtin_world
    from loadtest.simulate import load_run, simulate

    simulate(builtin_world("highway"), 0.5, 5, tmp_path / "run", progress=False)
    run = load_run(tmp_path / "run")
    offline = observe_run(run, 3, True, 0)
    source = replay_source(tmp_path / "run", 1)
    builder = MessageBuilder(3, source.origin_lon, source.origin_lat, gateway=False)
    _, bounds = run.step_bounds
    checked = 0
    for i, truth in enumerate(source.steps):
        reports = defaultdict(list)
        for req in builder.build(truth, 1765600000.0 + i * 0.1):
            for o in orjson.loads(req.body)["sensed"]:
                reports[o["object_id"].removeprefix("r0-")].append(
                    lonlat_to_local_m(o["lon"], o["lat"], source.origin_lon, source.origin_lat))
        for row in range(bounds[i], bounds[i + 1]):
            vid = str(run.vid[row])
            if run.kind[row] == 2:
                continue
            assert (vid in reports) == bool(offline.seen[row])
            if vid in reports:
                xy = np.mean(np.asarray(reports[vid], dtype=np.float64), axis=0)
                assert abs(xy[0] - offline.obs_x_m[row]) < 1e-6 and abs(xy[1] - offline.obs_y_m[row]) < 1e-6
                checked += 1
    assert checked > 1000


def test_bench_readers_of_prometheus_and_proc() -> None:
    import os

    from loadtest.bench_e2e import (
        histogram_buckets,
        histogram_quantile_upper,
        machine_cpu_s,
        metric_total,
        parse_prometheus,
        proc_cpu_s,
        process_tree,
    )

    text = "\n".join([
        "# HELP hvwatch_stream_lag due entries", 'hvwatch_stream_lag{partition="0"} 2.0',
        'hvwatch_stream_lag{partition="1"} 3.0', "hvwatch_worker_region_steps_total 10.0",
        'h_bucket{le="0.05"} 90.0', 'h_bucket{le="0.1"} 99.0', 'h_bucket{le="+Inf"} 100.0', "h_count 100.0",
    ])
    samples = parse_prometheus(text)
    assert metric_total(samples, "hvwatch_stream_lag") == 5.0
    assert metric_total(samples, "hvwatch_worker_region_steps") == 10.0
    after = histogram_buckets(samples, "h")
    assert after[0] == (0.05, 90.0) and after[-1][0] == float("inf")
    assert histogram_quantile_upper([], after, 0.99) == (0.1, 100)
    assert histogram_quantile_upper([], after, 0.90) == (0.05, 100)
    before = [(0.05, 90.0), (0.1, 90.0), (float("inf"), 90.0)]  # the 10 new ones: 9 <= 0.1 s, 1 above
    assert histogram_quantile_upper(before, after, 0.99) == (float("inf"), 10)
    assert histogram_quantile_upper(after, after, 0.99) == (None, 0)
    busy, total = machine_cpu_s()
    assert 0 <= busy <= total
    assert proc_cpu_s(os.getpid()) > 0 and proc_cpu_s(2**22 + 7) is None
    assert os.getpid() in process_tree(os.getpid())


def test_bench_e2e_answer_is_the_largest_pass_with_no_failure_below() -> None:
    from loadtest.bench_e2e import sustained_answer

    def levels(*outcomes: tuple[float, bool]) -> list[dict]:
        return [{"targets": t, "pass": ok} for t, ok in outcomes]

    # run out of order (the bisection): a lucky pass at 911 above the failure at 857 is no answer
    lucky = sustained_answer(levels((107, True), (911, True), (696, True), (857, False), (803.7, True)))
    assert lucky == {"max_targets": 803, "max_passing_targets": 911, "censored": True}
    clean = sustained_answer(levels((107, True), (214, True), (322, False), (268, False)))
    assert clean == {"max_targets": 214, "max_passing_targets": 214, "censored": False}
    assert sustained_answer(levels((107, False), (214, True)))["max_targets"] == 0
    assert sustained_answer([]) == {"max_targets": 0, "max_passing_targets": 0, "censored": False}


def test_bench_e2e_ramps_then_bisects_to_one_replica() -> None:
    from loadtest.bench_e2e import next_replicas

    ramp = [2, 4, 6, 9, 13, 17]

    def search(capacity: int, flaky: frozenset[int] = frozenset()) -> list[int]:
        tried: dict[int, bool] = {}
        order = []
        while (r := next_replicas(ramp, tried)) is not None:
            order.append(r)
            tried[r] = r <= capacity and r not in flaky
        return order

    # up the ramp to two failures in a row, then 7 and 8 between 6 (pass) and 9 (fail)
    assert search(8) == [2, 4, 6, 9, 13, 7, 8]
    assert search(6) == [2, 4, 6, 9, 13, 7]  # 7 fails: 6 is the answer, known to one replica
    assert search(1) == [2, 4]  # nothing passes: nothing to bisect
    assert search(100) == ramp  # everything passes: the ramp's end is the answer
    # one failing level (a hiccup) does not stop the ramp; the bisection starts from the largest pass
    assert search(9, flaky=frozenset({4})) == [2, 4, 6, 9, 13, 17, 11, 10]


def test_bench_e2e_measures_the_machine_scheduling_jitter() -> None:
    from services.host import scheduling_jitter_ms

    jitter = scheduling_jitter_ms(seconds=0.2, nap_s=0.002)
    assert jitter["n"] > 10 and jitter["sleep_ms"] == 2.0
    assert jitter["p50_ms"] <= jitter["p99_ms"] <= jitter["max_ms"]


class ScriptedClock:
    """Stands in for `time` inside `services.host`: every sleep lasts the nap plus a scripted lateness,
    every timed workload a scripted duration, so the readings' arithmetic is checked on known times."""

    def __init__(self, late_s: list[float] | None = None, work_s: list[float] | None = None) -> None:
        self.now = 1000.0
        self.late_s = list(late_s or [])
        self.work_s = list(work_s or [])
        self.perf_calls = 0

    def monotonic(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.now += seconds + self.late_s.pop(0)

    def perf_counter(self) -> float:
        # called in (start, end) pairs: the end of the i-th timing is its scripted duration later
        self.perf_calls += 1
        if self.perf_calls % 2 == 0:
            self.now += self.work_s.pop(0)
        return self.now


def test_scheduling_jitter_reports_the_lateness_not_the_sleep(monkeypatch: pytest.MonkeyPatch) -> None:
    from services import host

    late_ms = [0.5, 0.1, 0.3, 2.0, 0.2]
    clock = ScriptedClock(late_s=[ms / 1000.0 for ms in late_ms])
    monkeypatch.setattr(host, "time", clock)
    nap_s = 0.002
    # the loop stops at the first wake-up at or after `seconds`: the fifth one
    seconds = 4 * nap_s + sum(late_ms[:4]) / 1000.0 + nap_s / 2
    jitter = host.scheduling_jitter_ms(seconds=seconds, nap_s=nap_s)
    assert not clock.late_s and jitter["n"] == len(late_ms)
    p50, p99 = np.percentile(late_ms, [50, 99])
    assert jitter["p50_ms"] == pytest.approx(round(p50, 2)) == 0.3
    assert jitter["p99_ms"] == pytest.approx(round(p99, 2))
    assert jitter["max_ms"] == pytest.approx(2.0)
    assert jitter["sleep_ms"] == 2.0


def test_reference_work_reports_the_median_round_in_ms(monkeypatch: pytest.MonkeyPatch) -> None:
    """The warm-up run is not timed; the reading is the median of the timed rounds, in ms to 0.1."""
    from services import host

    clock = ScriptedClock(work_s=[0.0312, 0.0101, 0.0504, 0.0256, 0.0999])
    monkeypatch.setattr(host, "time", clock)
    assert host.reference_work_ms(rounds=5) == 31.2
    assert clock.perf_calls == 10 and not clock.work_s


def test_reference_work_is_a_fixed_workload_with_a_positive_reading() -> None:
    """The workload computes the same thing every time (what makes readings comparable across runs),
    and its real reading is a positive finite number of ms."""
    import math

    from services.host import _reference_work, reference_work_ms

    tracks = np.random.default_rng(0).random((64, 31, 2))
    assert _reference_work(tracks) == _reference_work(tracks.copy())
    ms = reference_work_ms(rounds=1)
    assert math.isfinite(ms) and ms > 0


def test_bench_e2e_projects_the_targets_all_cores_could_carry() -> None:
    from loadtest.bench_e2e import cpu_projection

    def level(targets: float, per_1000: float) -> dict:
        share = targets * per_1000 / 1000
        return {"targets": targets, "cpu": {"api_cores": share / 4, "worker_cores": share / 2,
                                            "client_cores": share / 4, "machine_busy_frac": 0.5,
                                            "machine_cores": 2}}

    projection = cpu_projection([level(100, 2.0), level(200, 2.0), level(400, 2.0)], cores=2)
    assert projection == {"stack_cores_per_1000_targets": 2.0, "targets_at_all_cores": 1000, "levels": 3}
    assert cpu_projection([], cores=2) is None


def test_bench_e2e_one_level_end_to_end(tmp_path, monkeypatch) -> None:
    """One small level of `hvwatch bench-e2e` against the real stack: nothing lost, every figure there."""
    import shutil
    from types import SimpleNamespace

    import loadtest.bench_e2e as bench

    if shutil.which("redis-server") is None:
        pytest.skip("redis-server not installed")
    monkeypatch.setattr(bench, "RUN_DIR", tmp_path / "bench-run")
    monkeypatch.setattr(bench, "RUN_MINUTES", 1.2)  # FIRST_STEP (60 s) + one level (9.5 s)
    args = SimpleNamespace(json=tmp_path / "e2e.json", png=tmp_path / "e2e.png", workers=1, targets=[50],
                           budget_s=300, measure_s=6.0)
    assert bench.run(args) == 0
    report = json.loads((tmp_path / "e2e.json").read_text())
    assert report["load"]["measure_s"] == 6.0 and report["stopped_early"] is None
    (level,) = report["levels"]
    assert level["replicas"] == 1 and level["targets"] > 20
    assert level["lost_updates"] == 0 and level["http_errors"] == 0
    assert level["region_steps_processed"] == level["region_steps_posted"] > 0
    assert level["obs_to_alarm_ms"]["n"] > 0  # the replica's abnormal HVs alarm within the level
    # the stages split each alarm's latency: their means add up to the whole one's
    stages = level["alarm_stages_ms"]
    assert all(stages[s]["n"] == level["obs_to_alarm_ms"]["n"] for s in ("ingest", "worker", "delivery"))
    assert stages["worker"]["p50_ms"] > 0
    assert sum(stages[s]["mean_ms"] for s in stages) == pytest.approx(level["obs_to_alarm_ms"]["mean_ms"],
                                                                       abs=0.01)
    assert report["max_targets"] == (int(level["targets"]) if level["pass"] else 0)
    machine = report["machine"]
    assert machine["reference_work_ms"]["start"] > 0 and machine["scheduling_jitter"]["n"] > 0
    assert (tmp_path / "e2e.png").stat().st_size > 1000
    # a budget too short for one level: refused, and the last report is not replaced by an empty one
    before = (tmp_path / "e2e.json").read_bytes()
    from services.cli import CliError

    with pytest.raises(CliError, match="--budget-s"):
        bench.run(SimpleNamespace(**{**vars(args), "budget_s": 1.0}))
    assert (tmp_path / "e2e.json").read_bytes() == before


def test_bench_e2e_writes_its_curve_beside_its_json(tmp_path) -> None:
    """A run written elsewhere (`--json OUT`) never overwrites the shipped `reports/bench-e2e.png`."""
    from pathlib import Path
    from types import SimpleNamespace

    from loadtest.bench_e2e import output_paths
    from services.cli import build_parser

    args = build_parser().parse_args(["bench-e2e", "--json", str(tmp_path / "run.json")])
    assert output_paths(args) == (tmp_path / "run.json", tmp_path / "run.png")
    args = build_parser().parse_args(["bench-e2e"])
    assert output_paths(args) == (Path("reports/bench-e2e.json"), Path("reports/bench-e2e.png"))
    given = SimpleNamespace(json=tmp_path / "a.json", png=tmp_path / "curve.png")
    assert output_paths(given) == (tmp_path / "a.json", tmp_path / "curve.png")


def test_bench_e2e_replaces_its_curve_whole_or_not_at_all(tmp_path) -> None:
    """Found by a review: the PNG was saved straight over the last one, so a run cut while it was
    written left a truncated curve beside a whole JSON. Now a new file is renamed over it: the old
    one is never opened for writing (a hard link to it keeps the old curve, byte for byte)."""
    import os

    from loadtest.bench_e2e import plot

    level = {"targets": 100.0, "p99_processed_ms": 20.0, "obs_to_alarm_ms": {"p99_ms": 30.0},
             "cpu": {"machine_busy_frac": 0.4}}
    png = tmp_path / "curve.png"
    plot([level], 100, png)
    first = png.read_bytes()
    assert first.startswith(b"\x89PNG") and list(tmp_path.iterdir()) == [png]
    old = tmp_path / "old.png"
    os.link(png, old)  # the same file as the curve, until the curve is replaced
    plot([level, {**level, "targets": 200.0}], 200, png)
    assert old.read_bytes() == first  # not rewritten in place
    assert png.read_bytes() != first and png.read_bytes().startswith(b"\x89PNG")
    assert png.stat().st_mode & 0o777 == 0o644  # an ordinary file, as savefig made it
    assert sorted(tmp_path.iterdir()) == [png, old]  # no temporary left beside it


def test_a_signal_ends_the_bench_ramp_after_its_level_and_a_second_aborts() -> None:
    import os
    import signal

    from loadtest.bench_e2e import ramp_signals

    previous = signal.getsignal(signal.SIGTERM)
    with pytest.raises(SystemExit) as aborted, ramp_signals().python_handlers() as signals:
        os.kill(os.getpid(), signal.SIGTERM)  # noted: the level being run goes on
        assert signals.signal == "SIGTERM"
        os.kill(os.getpid(), signal.SIGTERM)
    assert aborted.value.code == 128 + signal.SIGTERM
    assert signal.getsignal(signal.SIGTERM) is previous


@pytest.mark.slow
def test_a_run_the_service_has_not_caught_up_with_exits_1_and_says_so(tmp_path, capsys) -> None:
    """Found by a review: a service 30 s behind at the end (the fixed drain) had its alarms still to
    come counted as lost (468 "lost" of 1,508 that were all in the stream) and left out of the figures,
    the summary silent and the exit 0. Here the worker holds every step back for a minute (its due
    grace), so no step is processed within --drain-s."""
    from loadtest.demo import ServiceProcess
    from loadtest.scenarios import builtin_world
    from loadtest.simulate import simulate
    from services.cli import main

    run = tmp_path / "run"
    simulate(builtin_world("highway"), 0.3, 3, run, progress=False)
    env = {"HVWATCH_CAV_TOKENS": "cav", "HVWATCH_SUBSCRIBER_TOKENS": "sub", "HVWATCH_PREDICTOR": "cv",
           "HVWATCH_MAX_CLOCK_SKEW_S": "0", "HVWATCH_DUE_GRACE_MS": "60000"}
    with ServiceProcess(env=env, log_path=tmp_path / "up.log") as service:
        status = main(["loadtest", "--replay", str(run), "--url", service.url, "--token", "cav",
                       "--sub-token", "sub", "--drain-s", "2", "--json", str(tmp_path / "r.json")])
    out, err = capsys.readouterr()
    assert status == 1, err
    line = err.strip().splitlines()[-1]
    assert line.startswith("hvwatch loadtest: error: the service had not processed the last step 2")
    assert "not drained" in out and "--drain-s" in out
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["drained"] is False and report["alarms"]["lost"] is None  # unknown, not 0 or all


def test_the_summary_shows_late_samples_and_errors_by_kind() -> None:
    """A review: after a token rotation the summary named a connection error first while 600 of its
    618 failures were 401s; and samples stored after their step's detection were not shown at all."""
    report = {"simulated_s": 60.0, "send_wall_s": 20.0, "speedup_vs_realtime": 3.0, "rate": "max",
              "mode": "per-cav", "hvs": 120, "requests": 876, "requests_per_s": 650.0,
              "observations_per_s": 4000.0, "http_errors": {"401": 600}, "late_samples": 1195,
              "transport_errors": {"ClientConnectorError": 18}, "error_samples": ["ClientConnectorError: x"],
              "interrupted": None, "drained": True, "drain_s": 1.0,
              "alarms": {"unique": 0, "duplicate_ids": 0, "duplicate_steps": 0, "lost": 0},
              "detection": {"detected": 0, "n_abnormal": 8, "detection_rate": 0.0, "false_alarms": 0,
                            "fa_abnormal": 0, "fa_normal": 0, "n_normal": 100, "add_samples": None},
              "obs_to_alarm_ms": {"p50_ms": None, "p95_ms": None, "p99_ms": None, "n": 0},
              "lateness_ms": {"p99_ms": 1.0}}
    rows = dict(line.strip().split("  ", 1) for line in format_summary(report).splitlines())
    rows = {k.strip(): v.strip() for k, v in rows.items()}
    assert rows["HTTP errors (incl. transport)"].startswith("618 (401: 600, ClientConnectorError: 18)")
    assert rows["late samples"].startswith("1195 (stored after their step's detection")
    assert "not drained" not in rows


def test_the_client_reads_late_samples_from_the_apis_own_reply_bytes(redis_url: str) -> None:
    """The load test parses an ack only when its bytes say it must (`LATE_IN_ACK`, the batch test):
    checked on the replies the API really sends, single and batch, clean and with a late sample."""
    import asyncio

    from inprocess_api import api_client

    from loadtest.client import LATE_IN_ACK
    from services import keys
    from services.settings import Settings

    settings = Settings(redis_url=redis_url, partitions=1, max_clock_skew_s=0, cav_tokens="cav",
                        subscriber_tokens="sub", predictor="cv")
    t = 1_765_600_000.0
    region = keys.region_of(41.8077, -72.2540, settings.region_deg)

    def message(cav: str, seq: int) -> dict:
        return {"cav_id": cav, "seq": seq, "t": t, "own": {"lat": 41.8077, "lon": -72.2540}}

    async def go() -> list[bytes]:
        replies = []
        async with api_client(settings, "cav") as (app, http):
            replies.append((await http.post("/v1/shares", json=message("c1", 1))).content)
            replies.append((await http.post("/v1/shares:batch",
                                            json={"messages": [message("c2", 1)]})).content)
            # a worker committed the region at t's step: what comes for it now is late
            await app.state.redis.zadd(keys.region_index(0), {region: round(t * 10)})
            replies.append((await http.post("/v1/shares", json=message("c3", 1))).content)
            two = {"messages": [message("c4", 1), message("c5", 1)]}
            replies.append((await http.post("/v1/shares:batch", json=two)).content)
        return replies

    clean_single, clean_batch, late_single, late_batch = asyncio.run(go())
    assert json.loads(late_single)["late_samples"] == 1 and json.loads(late_batch)["late_samples"] == 2
    assert not LATE_IN_ACK.search(clean_single) and not LATE_IN_ACK.search(clean_batch)
    assert LATE_IN_ACK.search(late_single) and LATE_IN_ACK.search(late_batch)
    assert clean_batch.startswith(b'{"accepted":')
    assert b'"duplicates":0,"conflicts":0,"rate_limited":0,' in clean_batch
