"""End to end against offline: the live service's alarms are the offline pipeline's, target by target.

One short recorded run per scenario (`hvwatch simulate`; highway at noise 0 and 1, urban, with its
signals, branch roads and two directions, at noise 2; MCuSum and GLRT, whose states are wider, on
the highway at noise 0; two workers sharing the tiles at noise 1), replayed through the real
service (`hvwatch up` on the test Redis: API, worker(s), WebSocket) by the load-test client, and
the same run through the
offline pipeline (`services.errors.error_series` + the shipped detector, as `hvwatch eval-detect`
does). Same run, same perception seed, same noise level, same predictor and detector calibration:
every HV's first alarm step must be the same, and the set of alarmed HVs too.

The predictor is the shipped one with a detector calibration for the scenario (`cv` at least: it
needs no ONNX, so the test runs on any checkout). Tolerance: none. Positions cross the wire as
WGS84 degrees and are re-projected by the service around its region tile's origin; the round trip
moves a position by well under a micrometre, far below anything the detector can resolve, so
first-alarm steps are compared exactly.

Noise levels 0 and 1: live and offline agree exactly (every first alarm). Two things had to be
the same for that at noise > 0: the neighbour rule's lane width (the service's
`HVWATCH_LANE_WIDTH_M`, 3.5 m, is the built-in scenarios' that the offline windows read from the
run), and a target's detector state across a stretch where no CAV sees it (the service keeps it
for `target_forget_steps`, 60 s; offline keeps it always). At noise 0 neither showed, because
exact positions put vehicles far from the lateral cut and zero the statistic quickly.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from loadtest.client import LoadConfig, replay_source, run_load
from loadtest.demo import ServiceProcess
from services.paths import ARTIFACTS_DIR

pytestmark = pytest.mark.slow

ALPHA = 1e-3
MINUTES = 1.0


def _predictor(scenario: str) -> str:
    for name in ("meatp", "cv"):
        onnx_ok = name == "cv" or (ARTIFACTS_DIR / f"{scenario}-{name}.h1.onnx").is_file()
        if onnx_ok and (ARTIFACTS_DIR / f"{scenario}-{name}.detector.json").is_file():
            return name
    pytest.fail(f"no {scenario} detector calibration in models/artifacts (hvwatch calibrate makes one)")


_RUNS: dict[str, Path] = {}


def _recorded_run(scenario: str, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One short run per scenario, shared by its noise levels."""
    if scenario not in _RUNS:
        from loadtest.scenarios import builtin_world
        from loadtest.simulate import simulate

        out = tmp_path_factory.mktemp(f"e2e-{scenario}") / "run"
        simulate(builtin_world(scenario), MINUTES, 3, out, progress=False)
        _RUNS[scenario] = out
    return _RUNS[scenario]


def _offline_first_alarms(run_dir: Path, scenario: str, predictor: str, detector_kind: str,
                          vehicles: list[str], noise_level: int) -> dict[str, int]:
    from loadtest.simulate import load_run
    from services.calibrate import load_detector
    from services.errors import error_series
    from services.eval_detect import detect
    from services.metrics import first_alarm_steps

    run = load_run(run_dir)
    series = error_series(run, scenario, [predictor], noise_level, vehicles, cache_dir=None,
                          progress=False)[predictor]
    detector = load_detector(scenario, predictor, detector_kind, noise_level, ALPHA)
    (vids, steps), _, _ = detect(series, detector)
    return first_alarm_steps(vids, steps)


@pytest.mark.parametrize(
    ("scenario", "noise_level", "detector", "workers"),
    [("highway", 0, "cusum", 1), ("highway", 1, "cusum", 1), ("urban", 2, "cusum", 1),
     ("highway", 0, "mcusum", 1), ("highway", 0, "glrt", 1), ("highway", 1, "cusum", 2)],
)
def test_live_alarms_match_offline_target_by_target(tmp_path_factory: pytest.TempPathFactory, redis_url: str,
                                                    tmp_path: Path, scenario: str, noise_level: int,
                                                    detector: str, workers: int) -> None:
    recorded_run = _recorded_run(scenario, tmp_path_factory)
    predictor = _predictor(scenario)
    env = {"HVWATCH_REDIS_URL": redis_url, "HVWATCH_CAV_TOKENS": "cav-t",
           "HVWATCH_SUBSCRIBER_TOKENS": "sub-t",
           "HVWATCH_MAX_CLOCK_SKEW_S": "0", "HVWATCH_DUE_GRACE_MS": "1000", "HVWATCH_SCENARIO": scenario,
           "HVWATCH_PREDICTOR": predictor, "HVWATCH_DETECTOR": detector, "HVWATCH_ALPHA": str(ALPHA),
           "HVWATCH_NOISE_LEVEL": str(noise_level)}
    with ServiceProcess(env=env, log_path=tmp_path / "service.log", workers=workers) as service:
        service.wait_ready()
        cfg = LoadConfig(url=service.url, cav_token="cav-t", sub_token="sub-t", rate="max",
                         noise_level=noise_level, gateway=True, progress=False)
        report = run_load(replay_source(recorded_run, 1), cfg)
    assert report["http_errors"] == {} and report["transport_errors"] == {}, report["error_samples"]
    assert report["drained"] and report["alarms"]["lost"] == 0
    assert report["alarms"]["duplicate_ids"] == 0 and report["alarms"]["duplicate_steps"] == 0
    live = {vid.removeprefix("r0-"): step for vid, step in report["first_alarms"].items()}

    from loadtest.simulate import load_run

    run = load_run(recorded_run)
    hvs = sorted({str(v) for v, k in zip(run.vid.tolist(), run.kind.tolist(), strict=True) if k != 2})
    offline = _offline_first_alarms(recorded_run, scenario, predictor, detector, hvs, noise_level)
    assert len(offline) >= 3, "too few alarms in the short run for the comparison to mean anything"
    mismatched = {v: (offline.get(v), live.get(v)) for v in sorted(set(offline) | set(live))
                  if offline.get(v) != live.get(v)}
    assert not mismatched, f"(offline, live) first-alarm steps differ: {mismatched}"
