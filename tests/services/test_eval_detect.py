"""Detection evaluation: error series assembly, detector runs over vehicles, scoring, reports."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from services.calibrate import calibrate, load_detector
from services.cli import main
from services.detectors import build_detector, state_from_bytes, state_to_bytes
from services.errors import ErrorSeries, detection_vehicle_sets, error_series, series_from_windows
from services.eval_detect import (
    PAPER,
    detect,
    evaluate,
    grid,
    markdown,
    paper_figure,
    plots,
    scored_truth,
    statistic_paths,
)
from services.metrics import DETECTION_KEYS, score_detection

PARAMS = {
    "cusum": {"mu0": 0.3, "sigma0": 0.1, "mu1": 1.0, "sigma1": 0.4},
    "mcusum": {"mu0": 0.3, "sigma0": 0.1, "candidates": [[0.9, 0.4], [1.1, 0.4], [0.9, 0.5], [1.1, 0.5]]},
    "glrt": {"mu0": 0.3, "sigma0": 0.1, "nu_m": 0.3, "delta_m": 0.1, "window": 50},
}


def _series(rows: dict[str, tuple[int, int, np.ndarray]]) -> ErrorSeries:
    """Vehicles -> (kind, switch step, errors at steps 100, 101, ...) through the window path."""
    ids = np.array(sorted(rows))
    vehicle, t0, err = [], [], []
    for i, vid in enumerate(ids):
        e = rows[vid][2]
        vehicle += [i] * len(e)
        t0 += list(range(98, 98 + len(e)))  # the window at t0 predicts the error at t0 + 2
        err += list(e)
    kinds = np.array([rows[v][0] for v in ids])
    sw = np.array([rows[v][1] for v in ids])
    return series_from_windows(
        np.array(vehicle), np.array(t0), np.array(err), np.isfinite(err), ids, kinds, sw
    )


def test_series_from_windows_places_errors_at_t0_plus_two() -> None:
    ids = np.array(["b", "a", "c"])
    s = series_from_windows(
        np.array([0, 0, 0, 1]),
        np.array([10, 11, 14, 20]),
        np.array([1.0, 2.0, 3.0, 4.0]),
        np.array([True, True, True, False]),
        ids,
        np.array([0, 1, 0]),
        np.array([-1, 15, -1]),
    )
    assert s.vehicle_ids.tolist() == ["b"]  # "a" has no valid error, "c" no window
    assert s.start_step.tolist() == [12]
    assert s.steps_of(0).tolist() == [12, 13, 14, 15, 16]
    np.testing.assert_array_equal(s.errors_of(0), [1.0, 2.0, np.nan, np.nan, 3.0])


def test_series_horizon_shifts_errors_by_two_samples_per_model_step() -> None:
    ids = np.array(["a"])
    s = series_from_windows(
        np.array([0, 0]),
        np.array([10, 11]),
        np.array([1.0, 2.0]),
        np.array([True, True]),
        ids,
        np.array([0]),
        np.array([-1]),
        horizon_points=5,
    )
    assert s.steps_of(0).tolist() == [20, 21]


def test_series_select_matrix_split_and_save(tmp_path: Path) -> None:
    s = _series({"n1": (0, -1, np.array([0.1, 0.2, 0.3])), "a1": (1, 101, np.array([0.5, 0.6, np.nan, 0.8]))})
    assert s.vehicle_ids.tolist() == ["a1", "n1"]
    m, valid = s.matrix()
    assert m.shape == (2, 4) and valid.sum() == 6
    pre, post = s.pre_post_switch()
    assert sorted(pre.tolist()) == [0.1, 0.2, 0.3, 0.5] and sorted(post.tolist()) == [0.6, 0.8]
    sub = s.select(["n1", "zz"])
    assert sub.vehicle_ids.tolist() == ["n1"] and sub.errors.tolist() == [0.1, 0.2, 0.3]
    s.save(tmp_path / "s.npz")
    back = ErrorSeries.load(tmp_path / "s.npz")
    assert back.vehicle_ids.tolist() == s.vehicle_ids.tolist()
    np.testing.assert_array_equal(back.errors, s.errors)


def test_detect_and_evaluate_on_hand_built_errors() -> None:
    quiet = np.full(300, 0.3)
    jump = np.concatenate([np.full(50, 0.3), np.full(250, 1.5)])  # switch at step 150
    burst = quiet.copy()
    burst[200:220] = 1.5
    s = _series({"a1": (1, 150, jump), "a2": (1, 150, quiet), "n1": (0, -1, quiet), "n2": (0, -1, burst)})
    truth = {"a1": 150, "a2": 150, "n1": None, "n2": None, "n_missing": None}
    det = build_detector("cusum", PARAMS, 1e-3)
    (vids, steps), stats, alarms = detect(s, det)
    first_a1 = min(st for v, st in zip(vids, steps, strict=True) if v == "a1")
    # the CuSum increment at e = 1.5 is fixed, so the delay is ceil(b / increment) - 1 samples
    from services.detectors import gaussian_llr

    inc = float(gaussian_llr(np.array(1.5), 0.3, 0.1, 1.0, 0.4))
    assert first_a1 - 150 == int(np.ceil(det.threshold / inc)) - 1
    r = evaluate(s, truth, det, 1e-3)
    assert tuple(r) == DETECTION_KEYS
    assert (r["n_abnormal"], r["n_normal"], r["detected"], r["fa_abnormal"], r["fa_normal"]) == (
        2,
        3,
        1,
        0,
        1,
    )
    assert r["add_samples"] == first_a1 - 150 and r["detection_rate"] == 0.5
    assert r["threshold"] == det.threshold


def test_markdown_lays_out_the_paper_tables() -> None:
    cell = {
        "n_abnormal": 300,
        "n_normal": 300,
        "detected": 290,
        "fa_abnormal": 1,
        "fa_normal": 2,
        "false_alarms": 3,
        "add_samples": 9.5,
        "detection_rate": 290 / 300,
        "alpha": 1e-3,
        "threshold": 6.9,
    }
    doc = {
        "alpha": 1e-3,
        "test_sets": {},
        "skipped": [{"scenario": "urban", "predictor": "cslstm", "why": "x"}],
        "notes": [],
        "results": [
            {"scenario": "highway", "predictor": "meatp", "detector": "cusum", "noise_level": 0, **cell}
        ],
    }
    text = markdown(doc)
    assert "## CuSum" in text and "## MCuSum" in text and "## GLRT" in text
    assert "**290** (293)" in text and "**3 (1+2)** (0)" in text and "**9.5** (12.3)" in text
    assert "**96.7 %** (97.6 %)" in text
    assert "skipped urban cslstm" in text
    assert paper_figure("glrt", "meatp", "detected", "urban", 4) == 273
    assert paper_figure("cusum", "cv", "detected", "highway", 0) is None
    assert all(len(v) == 10 for d in PAPER.values() for p in d.values() for v in p.values())


def test_cli_rejects_all_with_data(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["eval-detect", "--all", "--data", "somewhere"]) == 2
    assert "--data" in capsys.readouterr().err


@pytest.mark.slow
def test_short_run_end_to_end_matches_streaming_per_target(short_highway_run, tmp_path: Path) -> None:
    """Calibrate cv on a real short run, evaluate, and replay one vehicle at a time through state bytes."""
    run = short_highway_run
    artifacts, cache = tmp_path / "artifacts", tmp_path / "cache"
    calibrate(run, "highway", ["cv"], noise_levels=(0,), progress=False, artifacts=artifacts, cache_dir=cache)
    sets = detection_vehicle_sets(run)
    truth = scored_truth(run, sets)
    assert len(truth) == len(sets.test_abnormal) + len(sets.test_normal) > 0
    series = error_series(run, "highway", ["cv"], 0, sets.all(), progress=False, cache_dir=cache)["cv"]
    again = error_series(run, "highway", ["cv"], 0, sets.all(), progress=False, cache_dir=cache)["cv"]
    np.testing.assert_array_equal(series.errors, again.errors)  # from the cache
    det = load_detector("highway", "cv", "cusum", 0, 0.05, artifacts)
    scored = series.select(truth.keys())
    result = evaluate(scored, truth, det, 0.05)
    assert result["n_abnormal"] == len(sets.test_abnormal) and result["n_normal"] == len(sets.test_normal)
    # the live path: every target alone, state through bytes between steps, must alarm identically
    (vids, steps), _, _ = detect(scored, det)
    live = []
    for v in range(len(scored)):
        blob = state_to_bytes("cusum", det.init(1))
        for step, e in zip(scored.steps_of(v), scored.errors_of(v), strict=True):
            state, alarm = det.update(state_from_bytes(blob)[1], np.array([e]))
            blob = state_to_bytes("cusum", state)
            if alarm[0]:
                live.append((scored.vehicle_ids[v], int(step)))
    assert sorted(live) == sorted(zip(vids.tolist(), steps.tolist(), strict=True))

    doc = grid(
        scenarios=("highway",),
        predictors=("cv", "meatp"),
        noise_levels=(0,),
        alpha=0.05,
        artifacts=artifacts,
        progress=False,
        cache_dir=cache,
        runs={"highway": run},
    )
    assert any(s["predictor"] == "meatp" for s in doc["skipped"])  # no calibration in artifacts
    assert len(doc["results"]) == 3
    for r in doc["results"]:
        assert set(DETECTION_KEYS) <= set(r)
    cusum = next(r for r in doc["results"] if r["detector"] == "cusum")
    assert {k: cusum[k] for k in DETECTION_KEYS} == result
    written = plots(doc, tmp_path)
    assert {p.name for p in written} == {"detection-statistic.png", "detection-alpha.png"}
    assert all(p.stat().st_size > 10_000 for p in written)


@pytest.mark.parametrize("kind", ["cusum", "mcusum", "glrt"])
def test_first_crossing_of_the_no_alarm_path_is_the_first_alarm(kind: str) -> None:
    """One statistic path scores every alpha exactly like a run with resets."""
    rng = np.random.default_rng(5)
    rows = {}
    for i in range(30):
        e = np.abs(rng.normal(0.3, 0.15, 200))
        j = int(rng.integers(20, 180))  # the series starts at step 100: the switch is at step 100 + j
        if i % 2:
            e[j:] += np.abs(rng.normal(0.6, 0.4, 200 - j))
        rows[f"v{i:02d}"] = (i % 2, 100 + j if i % 2 else -1, e)
    s = _series(rows)
    truth = {v: (r[1] if r[0] else None) for v, r in rows.items()}
    base = build_detector(kind, PARAMS, 0.1)
    paths = statistic_paths(s.select(truth.keys()), base)
    for alpha in (0.3, 0.05, 1e-3, 1e-6):
        det = build_detector(kind, PARAMS, alpha)
        (vids, steps), _, _ = detect(s.select(truth.keys()), det)
        expected = score_detection((vids, steps), truth, alpha=alpha, threshold=det.threshold)
        assert evaluate(s.select(truth.keys()), truth, det, alpha, paths) == expected
        assert evaluate(s, truth, det, alpha) == expected


def test_update_scenario_replaces_only_that_scenarios_entries() -> None:
    from services.eval_detect import merge_scenario

    def cell(sc: str, p: str, detected: int) -> dict:
        return {"scenario": sc, "predictor": p, "detector": "cusum", "noise_level": 0, "detected": detected}

    old = {"alpha": 1e-3, "results": [cell("highway", "meatp", 1), cell("urban", "meatp", 2)],
           "skipped": [{"scenario": "urban", "predictor": "cslstm", "why": "x"}],
           "horizon_study": [{"scenario": "highway", "h": 5}, {"scenario": "urban", "h": 5}],
           "notes": ["highway meatp: old note", "urban cv: kept"],
           "test_sets": {"highway": {"n": 1}, "urban": {"n": 2}},
           "alpha_sweep": {"highway": {"meatp": 1}, "urban": {"meatp": 2}}}
    new = {"alpha": 1e-3, "results": [cell("highway", "meatp", 9)], "skipped": [], "notes": [],
           "horizon_study": [{"scenario": "highway", "h": 1}], "test_sets": {"highway": {"n": 3}},
           "alpha_sweep": {"highway": {"meatp": 3}}, "example": {"highway": {}}}
    out = merge_scenario(old, new, "highway")
    assert [(r["scenario"], r["detected"]) for r in out["results"]] == [("highway", 9), ("urban", 2)]
    assert out["horizon_study"] == [{"scenario": "highway", "h": 1}, {"scenario": "urban", "h": 5}]
    assert out["skipped"] == old["skipped"] and out["notes"] == ["urban cv: kept"]
    assert out["test_sets"] == {"urban": {"n": 2}, "highway": {"n": 3}}
    assert out["alpha_sweep"] == {"urban": {"meatp": 2}, "highway": {"meatp": 3}}
    with pytest.raises(ValueError, match="alpha"):
        merge_scenario({**old, "alpha": 0.01}, new, "highway")


def test_update_predictor_replaces_only_that_predictors_entries() -> None:
    from services.eval_detect import merge_scenario

    def cell(sc: str, p: str, detected: int) -> dict:
        return {"scenario": sc, "predictor": p, "detector": "cusum", "noise_level": 0, "detected": detected}

    old = {"alpha": 1e-3,
           "results": [cell("urban", "cv", 1), cell("urban", "meatp", 2), cell("highway", "meatp", 3)],
           "skipped": [], "horizon_study": [{"scenario": "urban", "predictor": "meatp", "h": 5}],
           "notes": ["urban meatp: recalibrate", "urban cv: kept", "urban: short"],
           "test_sets": {"urban": {"n": 2}, "highway": {"n": 1}},
           "alpha_sweep": {"urban": {"cv": 1, "meatp": 2}, "highway": {"meatp": 3}}}
    new = {"alpha": 1e-3, "results": [cell("urban", "meatp", 9)], "skipped": [], "notes": ["urban: short"],
           "horizon_study": [], "test_sets": {"urban": {"n": 2}}, "alpha_sweep": {"urban": {"meatp": 8}}}
    out = merge_scenario(old, new, "urban", "meatp")
    assert [(r["scenario"], r["predictor"], r["detected"]) for r in out["results"]] == [
        ("highway", "meatp", 3), ("urban", "cv", 1), ("urban", "meatp", 9)]
    assert out["horizon_study"] == old["horizon_study"]  # none new: the old study stays
    assert out["notes"] == ["urban cv: kept", "urban: short"]
    assert out["alpha_sweep"] == {"highway": {"meatp": 3}, "urban": {"cv": 1, "meatp": 8}}
    study = {**new, "horizon_study": [{"scenario": "urban", "predictor": "meatp", "h": 1}]}
    assert merge_scenario(old, study, "urban", "meatp")["horizon_study"] == study["horizon_study"]


def test_cli_update_scenario_needs_all(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["eval-detect", "--update-scenario", "highway"]) == 2
    assert "--update-scenario" in capsys.readouterr().err
    assert main(["eval-detect", "--all", "--update-predictor", "meatp"]) == 2
    assert "--update-predictor" in capsys.readouterr().err


def test_cli_update_scenario_checks_the_report_before_the_grid(tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["eval-detect", "--all", "--update-scenario", "highway", "--json",
                 str(tmp_path / "none.json")]) == 2
    assert "run --all once" in capsys.readouterr().err
    (tmp_path / "old.json").write_text('{"alpha": 0.01, "results": []}')
    assert main(["eval-detect", "--all", "--update-scenario", "highway", "--json",
                 str(tmp_path / "old.json")]) == 2
    assert "--alpha" in capsys.readouterr().err
    for damaged in ('{"alpha": 0.0', "[1, 2]"):  # a JSONDecodeError and an AttributeError before
        (tmp_path / "old.json").write_text(damaged)
        assert main(["eval-detect", "--all", "--update-scenario", "highway", "--json",
                     str(tmp_path / "old.json")]) == 2
        assert "--json" in capsys.readouterr().err.strip().splitlines()[-1]


# ------------------------------------------------------- one cell on a user's own run (--data, --json)


def _sets(n_abnormal: int, n_normal: int, n_test_split: int, n_hvs: int):
    from services.errors import VehicleSets

    return VehicleSets(test_abnormal=[f"a{i}" for i in range(n_abnormal)],
                       test_normal=[f"n{i}" for i in range(n_normal)], calib_normal=[], calib_abnormal=[],
                       available={}, n_test_split=n_test_split, n_hvs=n_hvs)


def test_a_short_test_set_says_only_the_test_split_is_scored() -> None:
    """"only 6 abnormal vehicles (< 300); using all of them" read as every vehicle of the run scored."""
    from services.eval_detect import _say_if_short

    notes = _say_if_short(_sets(6, 300, 95, 317), "runs/grid30")
    assert notes == ["runs/grid30: only 6 abnormal vehicles in the test split (< 300): scoring all 6 of the "
                     "test split, which holds 95 of the run's 317 HVs"]
    assert _say_if_short(_sets(300, 300, 1000, 3333), "highway") == []


def test_the_lane_width_note_names_both_widths() -> None:
    from services.errors import lane_width_note

    assert lane_width_note(3.0, 3.5, "urban", "meatp") == (
        "run lane width 3.0 m; urban-meatp was trained on 3.5 m lanes: its neighbour slots are chosen "
        "on the run's roads")
    assert "3.25 m; highway-cslstm was trained on 3.5 m" in lane_width_note(3.25, 3.5, "highway", "cslstm")
    assert lane_width_note(3.5, 3.5, "urban", "meatp") is None
    assert lane_width_note(3.0, None, "urban", "cv") is None  # nothing trained: nothing to compare


def test_the_training_lane_width_is_read_from_the_model_card(tmp_path: Path, monkeypatch) -> None:
    from models.runtime import ModelFileError
    from services.errors import trained_lane_width_m

    assert trained_lane_width_m("highway", "meatp") == 3.5  # the shipped card
    assert trained_lane_width_m("highway", "cv") is None  # the baseline has no card
    monkeypatch.setenv("HVWATCH_ARTIFACTS_DIR", str(tmp_path))  # where the predictor is loaded from
    (tmp_path / "urban-meatp.card.json").write_text('{"data": {"lane_width_m": 3.2}}')
    assert trained_lane_width_m("urban", "meatp") == 3.2
    (tmp_path / "urban-cslstm.card.json").write_text('{"data": ')
    with pytest.raises(ModelFileError, match=r"urban-cslstm\.card\.json: not readable JSON"):
        trained_lane_width_m("urban", "cslstm")


@pytest.fixture()
def narrow_run(short_highway_run, tmp_path: Path) -> Path:
    """The short run as a user's own network of 3.0 m lanes (the shipped predictors': 3.5 m)."""
    import json
    import shutil

    out = tmp_path / "own"
    shutil.copytree(short_highway_run.path, out)
    meta = json.loads((out / "meta.json").read_text())
    (out / "meta.json").write_text(json.dumps({**meta, "scenario": "custom", "lane_width_m": 3.0}))
    return out


@pytest.mark.slow
def test_one_cell_on_own_data_says_the_lane_widths(
        narrow_run: Path, tmp_path: Path, monkeypatch, capsys: pytest.CaptureFixture[str]) -> None:
    """On a 3.0 m network the neighbour slots (so the errors) differ from those on the 3.5 m roads the
    shipped MEATP was trained on, with no word. The --json stays PROTOCOL §4's keys exactly."""
    import json

    import services.errors
    from loadtest.simulate import load_run
    from models.dataset import run_split

    monkeypatch.setattr(services.errors, "ERRORS_CACHE", tmp_path / "cache")
    monkeypatch.chdir(tmp_path)  # --data relative: the JSON records it absolute
    out = tmp_path / "cell.json"
    assert main(["eval-detect", "--predictor", "meatp", "--detector", "glrt", "--noise", "2",
                 "--alpha", "0.01", "--data", "own", "--json", str(out)]) == 0
    err = capsys.readouterr().err.splitlines()
    assert ("run lane width 3.0 m; highway-meatp was trained on 3.5 m lanes: its neighbour slots are "
            "chosen on the run's roads") in err
    run = load_run(narrow_run)
    sets = detection_vehicle_sets(run)
    split = run_split(run)
    assert len(sets.test_abnormal) < 300
    assert (f"own: only {len(sets.test_abnormal)} abnormal vehicles in the test split (< 300): "
            f"scoring all {len(sets.test_abnormal)} of the test split, which holds {len(split.test)} of the "
            f"run's {len(split.train) + len(split.val) + len(split.test)} HVs") in err
    doc = json.loads(out.read_text())
    assert list(doc) == list(DETECTION_KEYS) and doc["alpha"] == 0.01
    assert doc["n_abnormal"] == len(sets.test_abnormal) and doc["n_normal"] == len(sets.test_normal)


@pytest.mark.slow
def test_one_cell_says_nothing_of_lanes_as_wide_as_the_training_ones(
        short_highway_run, tmp_path: Path, monkeypatch, capsys: pytest.CaptureFixture[str]) -> None:
    import json

    import services.errors

    monkeypatch.setattr(services.errors, "ERRORS_CACHE", tmp_path / "cache")
    out = tmp_path / "cell.json"
    assert main(["eval-detect", "--predictor", "cv", "--data", str(short_highway_run.path),
                 "--json", str(out)]) == 0
    assert "lane width" not in capsys.readouterr().err  # cv: nothing trained, nothing to compare
    assert list(json.loads(out.read_text())) == list(DETECTION_KEYS)
