"""Detection evaluation, `hvwatch eval-detect` (PROTOCOL §4; the paper's Tables 5-7 and Figs. 4-5).

One cell: the shipped predictor and detector of `--scenario` (ONNX + detector JSON in
`models/artifacts/`) run over the prediction errors (`services.errors`) of the test vehicles of a
run (`--data DIR`, default the scenario's standard run), at `--noise L` and `--alpha A`:

- test vehicles: `services.errors.detection_vehicle_sets` (300 abnormal + 300 normal HVs of the
  test split, drawn by seed 0; all of the test split's, said on stderr, if it has fewer);
- every vehicle's detector starts at its first error and runs over every 10 Hz sample it has
  (a sample without an error leaves the state as it is); after an alarm it resets and goes on;
- scoring: `services.metrics.score_detection` (each vehicle judged by its first alarm; false
  alarms are vehicles, `false_alarms = fa_abnormal + fa_normal`, over the 600 vehicles).
- the run's lane width (the neighbour rule's, PROTOCOL §2) against the predictor's training data's
  (its model card): a line on stderr when they differ, as the model has not seen those roads.
The JSON has exactly PROTOCOL §4's keys (what the cell is of is in the command that wrote it, and
on stdout).

`--all`: every (scenario, predictor, detector, noise level) on the standard runs into
`reports/detection.json` and `reports/detection.md` (tables laid out like the paper's Tables 5-7,
ours beside the paper's), plus plots: `reports/detection-statistic.png` (W_n of a detected
abnormal vehicle and of a normal one, switch and threshold marked: Figs. 4-5) and
`reports/detection-alpha.png` (detection rate and false alarms against alpha). Predictors without
a shipped model or detector calibration are skipped, and the report says so.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from services.calibrate import detector_path, load_detector, resolve_run
from services.cli import NOISE_LEVELS, PREDICTORS, SCENARIOS
from services.detectors import KINDS, Detector
from services.files import write_atomic, write_json
from services.metrics import DETECTION_KEYS, score_detection
from services.paths import REPORTS_DIR
from services.windows import MODEL_STEP_S

PREDICTOR_LABELS = {"cv": "CV", "cslstm": "CS-LSTM", "meatp-noshare": "MEATP w/o shared information",
                    "meatp": "MEATP w shared information"}
DETECTOR_LABELS = {"cusum": "CuSum", "mcusum": "MCuSum", "glrt": "GLRT"}
STUDY_NOISE_LEVELS = (0, 4)  # the horizon study covers the goals' noise levels (each h costs a window pass)
ALPHA_SWEEP = (1e-1, 3e-2, 1e-2, 3e-3, 1e-3, 3e-4, 1e-4, 1e-5, 1e-6)

# The paper's Tables 5-7 (SUMO; 300 abnormal test vehicles): per detector, predictor and figure,
# highway noise 0-4 then urban noise 0-4. Rates in %.
PAPER: dict[str, dict[str, dict[str, list[float]]]] = {
    "cusum": {
        "cslstm": {"detected": [267, 264, 263, 239, 226, 271, 262, 258, 225, 223],
                   "false_alarms": [7, 16, 26, 31, 59, 20, 22, 35, 59, 67],
                   "add_samples": [18.7, 31.3, 30.4, 28.7, 25.5, 30.1, 25.1, 32.6, 33.4, 31.7],
                   "detection_rate": [89.0, 88.0, 87.7, 79.7, 75.3, 90.3, 87.3, 86.0, 75.0, 74.3]},
        "meatp-noshare": {"detected": [282, 278, 270, 261, 250, 277, 273, 269, 270, 259],
                          "false_alarms": [7, 16, 21, 33, 42, 13, 17, 25, 28, 35],
                          "add_samples": [22.0, 25.4, 24.3, 25.5, 30.1, 25.5, 30.3, 28.2, 27.3, 27.5],
                          "detection_rate": [94.0, 92.7, 90.0, 87.0, 83.3, 92.3, 89.6, 91.0, 90.0, 86.3]},
        "meatp": {"detected": [293, 291, 290, 288, 285, 289, 284, 286, 286, 283],
                  "false_alarms": [0, 1, 1, 2, 4, 6, 10, 8, 8, 11],
                  "add_samples": [12.3, 18.3, 17.1, 19.6, 23.2, 18.4, 13.6, 14.8, 15.2, 18.7],
                  "detection_rate": [97.6, 97.0, 96.7, 96.0, 95.0, 96.3, 94.7, 95.3, 95.3, 94.3]},
    },
    "mcusum": {
        "cslstm": {"detected": [263, 258, 241, 225, 213, 265, 260, 224, 219, 207],
                   "false_alarms": [18, 32, 42, 49, 60, 17, 29, 51, 65, 71],
                   "add_samples": [37.3, 24.0, 16.7, 14.5, 11.7, 12.5, 15.9, 16.8, 11.6, 12.8],
                   "detection_rate": [87.7, 86.0, 80.3, 75.0, 71.0, 88.3, 86.7, 74.7, 73.0, 69.0]},
        "meatp-noshare": {"detected": [271, 267, 262, 255, 253, 263, 257, 253, 251, 228],
                          "false_alarms": [12, 23, 23, 26, 31, 14, 21, 25, 27, 57],
                          "add_samples": [33.9, 27.9, 30.2, 28.6, 27.3, 20.7, 23.7, 27.2, 27.6, 25.7],
                          "detection_rate": [90.3, 89.0, 87.3, 85.0, 84.3, 87.6, 85.6, 84.3, 83.7, 76.0]},
        "meatp": {"detected": [291, 288, 287, 284, 283, 287, 283, 283, 281, 278],
                  "false_alarms": [4, 6, 8, 10, 10, 6, 10, 11, 11, 15],
                  "add_samples": [14.9, 18.2, 23.7, 22.5, 20.1, 16.0, 19.8, 18.6, 18.1, 19.5],
                  "detection_rate": [97.0, 96.0, 95.7, 94.7, 94.3, 95.7, 94.3, 94.3, 93.6, 92.6]},
    },
    "glrt": {
        "cslstm": {"detected": [252, 233, 234, 220, 201, 243, 229, 231, 218, 195],
                   "false_alarms": [24, 32, 36, 56, 74, 26, 32, 44, 75, 75],
                   "add_samples": [27.1, 27.5, 23.7, 24.5, 26.3, 24.3, 29.0, 28.7, 28.2, 29.3],
                   "detection_rate": [84.0, 77.7, 78.0, 73.3, 67.0, 81.0, 76.3, 77.0, 72.7, 65.0]},
        "meatp-noshare": {"detected": [271, 259, 260, 258, 248, 268, 254, 253, 250, 245],
                          "false_alarms": [18, 23, 27, 27, 38, 25, 32, 34, 37, 50],
                          "add_samples": [22.5, 25.7, 20.1, 22.6, 25.0, 31.4, 33.2, 31.7, 32.1, 33.5],
                          "detection_rate": [90.3, 86.3, 86.7, 86.0, 82.7, 89.3, 84.7, 84.3, 83.3, 81.7]},
        "meatp": {"detected": [287, 286, 283, 280, 279, 283, 283, 280, 278, 273],
                  "false_alarms": [5, 6, 7, 11, 13, 10, 11, 13, 14, 16],
                  "add_samples": [21.4, 20.1, 21.8, 23.3, 23.9, 23.0, 20.4, 21.0, 20.2, 24.9],
                  "detection_rate": [95.7, 95.3, 94.3, 93.3, 93.0, 94.3, 94.3, 93.3, 92.7, 91.0]},
    },
}


def paper_figure(detector: str, predictor: str, figure: str, scenario: str, noise_level: int) -> float | None:
    table = PAPER.get(detector, {}).get(predictor)
    if table is None:
        return None
    return table[figure][(0 if scenario == "highway" else 5) + int(noise_level)]


# --------------------------------------------------------------------------------------- the core


def detect(series, detector: Detector) -> tuple[tuple[np.ndarray, np.ndarray], np.ndarray, np.ndarray]:
    """Run the detector over every vehicle's error series (pure).

    Returns ((alarm vids, alarm steps), statistic [V, T], alarms [V, T]); column j of vehicle v is
    step `series.start_step[v] + j`.
    """
    errors, valid = series.matrix()
    if errors.shape[1] == 0:
        return (np.zeros(0, dtype=object), np.zeros(0, dtype=np.int64)), errors, valid
    stats, alarms = detector.run(errors, valid)
    rows, cols = np.nonzero(alarms)
    steps = series.start_step[rows] + cols
    return (series.vehicle_ids[rows], steps.astype(np.int64)), stats, alarms


def statistic_paths(series, detector: Detector) -> np.ndarray:
    """W_n [V, T] of every vehicle with no alarm ever (threshold +inf), NaN-free (pure).

    Scoring judges each vehicle by its first alarm, and until its first alarm a detector's path
    does not depend on the threshold; so the first alarm at threshold b is the first n with
    W_n >= b on this path, for every b at once (exactly what `detect` finds with resets).
    """
    import dataclasses

    errors, valid = series.matrix()
    if errors.shape[1] == 0:
        return errors
    stats, _ = dataclasses.replace(detector, threshold=math.inf).run(errors, valid)
    return stats


def first_alarms_at(series, stats: np.ndarray, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """(vids, steps) of each vehicle's first crossing of `threshold` on its no-alarm path."""
    if stats.shape[1] == 0:
        return np.zeros(0, dtype=object), np.zeros(0, dtype=np.int64)
    crossed = stats >= threshold
    rows = np.flatnonzero(crossed.any(axis=1))
    cols = crossed[rows].argmax(axis=1)
    return series.vehicle_ids[rows], (series.start_step[rows] + cols).astype(np.int64)


def evaluate(series, truth: dict[str, int | None], detector: Detector, alpha: float,
             stats: np.ndarray | None = None) -> dict[str, Any]:
    """PROTOCOL §4 figures of a detector on the error series of the scored vehicles `truth`.

    `series` must hold exactly the vehicles of `truth` that have errors (`series.select(truth)`)
    when `stats` (its `statistic_paths`) is given, to reuse one path for many thresholds.
    """
    if stats is None:
        series = series.select(truth.keys())
        stats = statistic_paths(series, detector)
    alarms = first_alarms_at(series, stats, detector.threshold)
    return score_detection(alarms, truth, alpha=alpha, threshold=detector.threshold)


def scored_truth(run, sets) -> dict[str, int | None]:
    from models.dataset import switch_steps

    sw = switch_steps(run)
    index = {v: i for i, v in enumerate(np.asarray(run.vehicle_ids).astype(str).tolist())}
    truth: dict[str, int | None] = {v: int(sw[index[v]]) for v in sets.test_abnormal}
    truth.update({v: None for v in sets.test_normal})
    return truth


def _say_if_short(sets, where: str) -> list[str]:
    """A line per kind the test split has fewer than N_TEST_EACH of. Each says that only the test
    split is scored, and its share of the run: "using all of them" read as every vehicle of the run."""
    from services.errors import N_TEST_EACH

    notes = []
    for name, chosen in (("abnormal", sets.test_abnormal), ("normal", sets.test_normal)):
        if len(chosen) < N_TEST_EACH:
            notes.append(f"{where}: only {len(chosen)} {name} vehicles in the test split (< {N_TEST_EACH}): "
                         f"scoring all {len(chosen)} of the test split, which holds {sets.n_test_split} "
                         f"of the run's {sets.n_hvs} HVs")
    return notes


# ------------------------------------------------------------------------------------ one cell (CLI)


# One cell's coordinates. The parser leaves them None so that one given with --all, which would be
# ignored (the grid covers them all), is seen and refused before hours of work; a cell fills them here.
CELL_DEFAULTS: dict[str, Any] = {"scenario": "highway", "predictor": "meatp", "detector": "cusum", "noise": 0}
ALL_IGNORES = {
    "scenario": "it evaluates both scenarios; --update-scenario S recomputes one",
    "predictor": "it evaluates every predictor; --update-scenario S --update-predictor P recomputes one",
    "detector": "it evaluates every detector",
    "noise": "it evaluates every noise level",
}


def run(args) -> int:
    from services.calibrate import DetectorFileError
    from services.cli import CliError
    from services.errors import (
        detection_vehicle_sets,
        error_series,
        predictor_artifact,
        predictor_available,
        run_lane_width_note,
    )

    if getattr(args, "update_scenario", None) and not args.all:
        raise CliError("--update-scenario: goes with --all (it updates the full report)")
    if getattr(args, "update_predictor", None) and not getattr(args, "update_scenario", None):
        raise CliError("--update-predictor: goes with --all --update-scenario S")
    if getattr(args, "horizons", None) is not None and not args.all:
        raise CliError("--horizons: goes with --all (the sensitivity study of the full report)")
    if args.all:
        if args.data:
            raise CliError("--data: --all evaluates the scenarios' standard runs; drop --data or --all")
        for name, why in ALL_IGNORES.items():
            if getattr(args, name, None) is not None:
                raise CliError(f"--{name}: not with --all ({why})")
        return run_all(args)
    for name, value in CELL_DEFAULTS.items():
        if getattr(args, name, None) is None:
            setattr(args, name, value)
    if not predictor_available(args.scenario, args.predictor):
        raise CliError(f"--predictor: {args.predictor} has no shipped model for {args.scenario} "
                       f"({predictor_artifact(args.scenario, args.predictor)} is missing)")
    try:
        detector = load_detector(args.scenario, args.predictor, args.detector, args.noise, args.alpha)
    except FileNotFoundError as exc:
        raise CliError(f"--predictor: {exc}") from None
    except DetectorFileError as exc:  # the file is damaged, not --noise wrong: its message names it
        raise CliError(str(exc)) from None
    except ValueError as exc:
        raise CliError(f"--noise: {exc}") from None
    run_ = resolve_run(args.scenario, args.data)
    sets = detection_vehicle_sets(run_)
    for note in _say_if_short(sets, str(run_.path)):
        print(note, file=sys.stderr)
    if not sets.test_abnormal and not sets.test_normal:
        raise CliError(f"--data: {run_.path} has no test vehicles to score")
    note = run_lane_width_note(run_, args.scenario, args.predictor)
    if note is not None:
        print(note, file=sys.stderr)
    series = error_series(run_, args.scenario, [args.predictor], args.noise, sets.all())[args.predictor]
    result = evaluate(series, scored_truth(run_, sets), detector, args.alpha)
    assert tuple(result) == DETECTION_KEYS
    rate = result["detection_rate"]
    add = result["add_samples"]
    print(f"{args.scenario} {args.predictor} {args.detector} noise {args.noise} alpha {args.alpha:g} "
          f"(b = {detector.threshold:.2f}) on {run_.path}:")
    print(f"  detected {result['detected']}/{result['n_abnormal']} "
          f"({'n/a' if rate is None else f'{100 * rate:.1f} %'}), false alarms {result['false_alarms']} "
          f"({result['fa_abnormal']} abnormal before switch + {result['fa_normal']} of "
          f"{result['n_normal']} normal), "
          f"ADD {'n/a' if add is None else f'{add:.1f}'} samples")
    if args.json:
        write_json(args.json, result)
        print(f"wrote {args.json}")
    return 0


# ----------------------------------------------------------------------------------------- the grid


def grid(scenarios=SCENARIOS, predictors=PREDICTORS, noise_levels=NOISE_LEVELS, alpha: float = 1e-3, *,
         artifacts: Path | None = None, progress: bool = True, cache_dir: Path | None = None,
         runs: dict[str, Any] | None = None) -> dict[str, Any]:
    """Every cell of the grid, plus what the plots need. `runs` overrides the standard runs."""
    from services.errors import detection_vehicle_sets, error_series, predictor_available

    results: list[dict[str, Any]] = []
    skipped: list[dict[str, str]] = []
    notes: list[str] = []
    test_sets: dict[str, Any] = {}
    sweep: dict[str, Any] = {}
    example: dict[str, Any] = {}
    for scenario in scenarios:
        usable = []
        for p in predictors:
            if not predictor_available(scenario, p):
                skipped.append({"scenario": scenario, "predictor": p, "why": "no shipped model (ONNX)"})
            elif not detector_path(scenario, p, artifacts).is_file():
                skipped.append({"scenario": scenario, "predictor": p, "why": "no detector calibration JSON"})
            else:
                usable.append(p)
        if not usable:
            continue
        run_ = runs[scenario] if runs and scenario in runs else resolve_run(scenario, None)
        sets = detection_vehicle_sets(run_)
        notes += _say_if_short(sets, scenario)
        truth = scored_truth(run_, sets)
        test_sets[scenario] = {"run": run_.label, "n_abnormal": len(sets.test_abnormal),
                               "n_normal": len(sets.test_normal), "available": sets.available}
        from services.calibrate import load_detector_doc
        from services.errors import predictor_fingerprint

        docs = {p: load_detector_doc(scenario, p, artifacts) for p in usable}
        calibrated = {p: set(docs[p]["noise_levels"]) for p in usable}
        for p in usable:
            if docs[p].get("data", {}).get("predictor_sha256") != predictor_fingerprint(scenario, p):
                notes.append(f"{scenario} {p}: the detector calibration was made with another version of the "
                             "predictor; recalibrate (`hvwatch calibrate`)")
        for p in usable:
            missing = [n for n in noise_levels if str(n) not in calibrated[p]]
            if missing:
                skipped.append({"scenario": scenario, "predictor": p,
                                "why": f"not calibrated at noise level(s) {missing}"})
        for level in noise_levels:
            at_level = [p for p in usable if str(level) in calibrated[p]]
            series = error_series(run_, scenario, at_level, level, sets.all(), progress=progress,
                                  cache_dir=cache_dir)
            for p in at_level:
                scored = series[p].select(truth.keys())
                paths = {}
                for kind in KINDS:
                    det = load_detector(scenario, p, kind, level, alpha, artifacts)
                    paths[kind] = statistic_paths(scored, det)
                    cell = evaluate(scored, truth, det, alpha, paths[kind])
                    results.append({"scenario": scenario, "predictor": p, "detector": kind,
                                    "noise_level": level, **cell})
                if level == 0:
                    sweep.setdefault(scenario, {})[p] = alpha_sweep(scored, truth, scenario, p, artifacts,
                                                                    paths)
                    if p == _best(usable):
                        example[scenario] = statistic_example(scored, truth, load_detector(
                            scenario, p, "cusum", 0, alpha, artifacts), p)
    return {"alpha": alpha, "protocol": "PROTOCOL.md §4", "test_sets": test_sets, "skipped": skipped,
            "notes": notes, "results": results, "alpha_sweep": sweep, "example": example}


def horizon_study(scenario: str, predictor: str, horizons=(1, 5), noise_levels=NOISE_LEVELS,
                  alpha: float = 1e-3, *, run_=None, progress: bool = True,
                  cache_dir: Path | None = None) -> list[dict[str, Any]]:
    """Sensitivity to the prediction horizon h (PROTOCOL's default is h = 1, which the service uses).

    For each h: calibrate f and g on errors of point h of the prediction made 2 h samples earlier
    (same vehicles, same rules, nothing written) and score the test vehicles. Shows how much of the
    abnormal signal a 0.2 s error carries next to the observation noise of Z.
    """
    from services.calibrate import calibrate
    from services.detectors import build_detector
    from services.errors import detection_vehicle_sets, error_series

    run_ = resolve_run(scenario, None) if run_ is None else run_
    sets = detection_vehicle_sets(run_)
    truth = scored_truth(run_, sets)
    rows: list[dict[str, Any]] = []
    for h in horizons:
        doc = calibrate(run_, scenario, [predictor], noise_levels, progress=progress, cache_dir=cache_dir,
                        horizon_points=h, write=False)[predictor]
        for level in noise_levels:
            series = error_series(run_, scenario, [predictor], level, sets.all(), progress=progress,
                                  cache_dir=cache_dir, horizon_points=h)[predictor]
            scored = series.select(truth.keys())
            section = doc["noise_levels"][str(level)]
            for kind in KINDS:
                det = build_detector(kind, section, alpha)
                cell = evaluate(scored, truth, det, alpha, statistic_paths(scored, det))
                rows.append({"scenario": scenario, "predictor": predictor, "horizon_points": h,
                             "detector": kind, "noise_level": level,
                             "f": [section["f"]["mu"], section["f"]["sigma"]],
                             "g": [section["g"]["mu"], section["g"]["sigma"]], **cell})
    return rows


def _best(usable: list[str]) -> str:
    for p in ("meatp", "meatp-noshare", "cslstm", "cv"):
        if p in usable:
            return p
    return usable[0]


def alpha_sweep(scored, truth, scenario: str, predictor: str, artifacts: Path | None,
                paths: dict[str, np.ndarray]) -> dict[str, Any]:
    out: dict[str, Any] = {"alpha": list(ALPHA_SWEEP)}
    for kind in KINDS:
        cells = [evaluate(scored, truth, load_detector(scenario, predictor, kind, 0, a, artifacts), a,
                          paths[kind]) for a in ALPHA_SWEEP]
        out[kind] = {"detection_rate": [c["detection_rate"] for c in cells],
                     "false_alarms": [c["false_alarms"] for c in cells],
                     "add_samples": [c["add_samples"] for c in cells]}
    return out


def statistic_example(scored, truth, detector: Detector, predictor: str) -> dict[str, Any]:
    """W_n of one detected abnormal vehicle (delay nearest the median) and one normal vehicle."""
    (vids, steps), stats, alarms = detect(scored, detector)
    first: dict[str, int] = {}
    for v, s in zip(vids.tolist(), steps.tolist(), strict=True):
        first[v] = min(first.get(v, s), s)
    detected = [(first[v] - truth[v], v) for v in scored.vehicle_ids.tolist()
                if truth.get(v) is not None and v in first and first[v] >= truth[v]]
    out: dict[str, Any] = {"predictor": predictor, "detector": detector.kind, "threshold": detector.threshold}
    index = {v: i for i, v in enumerate(scored.vehicle_ids.tolist())}
    if detected:
        detected.sort()
        delay, v = detected[len(detected) // 2]
        i = index[v]
        n = scored.lengths[i]
        out["abnormal"] = {"vid": v, "switch_step": truth[v], "first_alarm": first[v], "delay": delay,
                           "steps": scored.steps_of(i).tolist(), "stat": stats[i, :n].tolist()}
    normals = [v for v in scored.vehicle_ids.tolist() if truth.get(v, 0) is None and v in index]
    if normals:
        quiet = [v for v in normals if v not in first]
        # the quiet vehicle whose statistic came closest to the threshold shows the most
        v = max(quiet, key=lambda q: float(np.max(stats[index[q]], initial=0.0))) if quiet else normals[0]
        i = index[v]
        n = scored.lengths[i]
        out["normal"] = {"vid": v, "steps": scored.steps_of(i).tolist(), "stat": stats[i, :n].tolist(),
                         "alarms": int(alarms[i].sum())}
    return out


# ------------------------------------------------------------------------------------------ reports


def _fmt(value: float | None, figure: str) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "–"
    if figure == "detection_rate":
        return f"{100 * value:.1f} %" if value <= 1.0 else f"{value:.1f} %"
    if figure == "add_samples":
        return f"{value:.1f}"
    return f"{int(value)}"


GOALS = {"rate_noise0": 0.98, "add_noise0": 10.0, "fa_noise0": 1, "rate_noise4": 0.95,
         "urban_gap_points": 2.0}
WHY = [
    "Why the goals are missed (see the f/g table): the error is over 0.2 s (h = 1). At noise 0 the "
    "errors are tiny and heavy-tailed: hard braking of normal drivers gives 0.3-0.6 m errors that a "
    "Gaussian f fitted with SD ~0.06 m scores as 5-10 SD events, so one such sample pushes the "
    "paper's Gaussian log-likelihood ratio past b (about 1 % of normal samples exceed b alone, and a "
    "vehicle has ~340 samples on the highway, ~1000 in town): most normal vehicles alarm, and "
    "abnormal ones alarm before their switch, whatever alpha (see detection-alpha.png). At noise >= 1 "
    "the error is dominated by the observation noise of Z itself (SD 0.2-0.4 m per coordinate, which "
    "no predictor can foresee) and f and g coincide to within 1-3 cm: the detectors are at chance. "
    "Levels 1 and 3 (and 2 and 4) give the same errors because the noise mean is a common offset of "
    "every observation, which cancels in Z - mu. The sensitivity table below shows longer horizons.",
    "",
    "Evidence (`hvwatch diagnose-detect --all`, reports/detection-diagnosis.md): every highway normal "
    "vehicle's false alarm follows braking or accelerating in the 1.5 s before it (65 % hard braking, "
    "< -3 m/s², which fills 20 % of their time), and a constant-acceleration extrapolation of the exact "
    "positions, with no predictor at all, still raises ~270 false alarms: the bursts of 0.2 s errors "
    "at braking onsets, not the predictor, break the Gaussian CuSum here.",
    "",
]


def goals_section(doc: dict[str, Any], artifacts: Path | None = None) -> list[str]:
    """The issue's goals (highway, MEATP with sharing, CuSum) against our cells, and what f and g say."""
    cells = {(r["scenario"], r["predictor"], r["detector"], r["noise_level"]): r for r in doc["results"]}
    hw0, hw4 = cells.get(("highway", "meatp", "cusum", 0)), cells.get(("highway", "meatp", "cusum", 4))
    ur0 = cells.get(("urban", "meatp", "cusum", 0))
    lines = ["## Goals (highway, MEATP with sharing, CuSum, alpha as above)", "",
             "| goal | ours | met |", "|---|---|---|"]

    def row(label: str, ours: float | None, ok: bool | None, text: str) -> None:
        lines.append(f"| {label} | {text if ours is not None else '–'} | "
                     f"{'–' if ok is None else ('yes' if ok else 'no')} |")

    if hw0:
        rate, add, fa = hw0["detection_rate"], hw0["add_samples"], hw0["false_alarms"]
        row("noise 0: detection rate >= 98 %", rate, rate is not None and rate >= GOALS["rate_noise0"],
            f"{100 * rate:.1f} % (short by {100 * (GOALS['rate_noise0'] - rate):.1f} points)"
            if rate is not None and rate < GOALS["rate_noise0"] else f"{100 * (rate or 0):.1f} %")
        row("noise 0: ADD <= 10 samples", add, add is not None and add <= GOALS["add_noise0"],
            "–" if add is None else f"{add:.1f} samples")
        row("noise 0: <= 1 false alarm of 600", fa, fa <= GOALS["fa_noise0"],
            f"{fa} ({hw0['fa_abnormal']} abnormal before switch + {hw0['fa_normal']} normal)")
    if hw4:
        rate = hw4["detection_rate"]
        row("noise 4: detection rate >= 95 %", rate, rate is not None and rate >= GOALS["rate_noise4"],
            f"{100 * (rate or 0):.1f} %")
    if hw0 and ur0 and hw0["detection_rate"] is not None and ur0["detection_rate"] is not None:
        gap = 100 * (hw0["detection_rate"] - ur0["detection_rate"])
        row("urban within 2 points of highway (noise 0)", gap, abs(gap) <= GOALS["urban_gap_points"],
            f"urban {100 * ur0['detection_rate']:.1f} % vs highway {100 * hw0['detection_rate']:.1f} %")
    lines += ["", *WHY, "Fitted f (normal validation vehicles) and g (abnormal training vehicles after the "
              "switch), mean / SD of e in metres, from the shipped detector JSON:", "",
              "| scenario | predictor | " + " | ".join(f"noise {n}: f ; g" for n in NOISE_LEVELS) + " |",
              "|---|---|" + "---|" * len(NOISE_LEVELS)]
    for scenario in SCENARIOS:
        for p in PREDICTORS:
            path = detector_path(scenario, p, artifacts)
            if not path.is_file():
                continue
            levels = json.loads(path.read_text())["noise_levels"]
            row_cells = []
            for n in NOISE_LEVELS:
                sec = levels.get(str(n))
                row_cells.append("–" if sec is None else f"{sec['f']['mu']:.3f}/{sec['f']['sigma']:.3f} ; "
                                 f"{sec['g']['mu']:.3f}/{sec['g']['sigma']:.3f}")
            lines.append(f"| {scenario} | {p} | " + " | ".join(row_cells) + " |")
    lines.append("")
    return lines


def markdown(doc: dict[str, Any]) -> str:
    figures = (("detected", "detected"), ("false_alarms", "false alarms"), ("add_samples", "ADD (samples)"),
               ("detection_rate", "detection rate"))
    cells = {(r["scenario"], r["predictor"], r["detector"], r["noise_level"]): r for r in doc["results"]}
    lines = ["# Detection results (PROTOCOL §4; paper Tables 5-7)", "",
             f"alpha = {doc['alpha']:g} (CuSum and GLRT b = |log alpha| = {abs(math.log(doc['alpha'])):.2f}, "
             f"MCuSum b = log(4/alpha) = {math.log(4 / doc['alpha']):.2f}). Each cell: **ours** (paper). "
             "Ours on the SUMO standard runs (60 min, seed 0) of this repository; the paper's on its own "
             "SUMO data.",
             "False alarms: ours counts vehicles whose first alarm is a false one, over all 600 test "
             "vehicles (abnormal before their switch + normal); the paper counts false alarms "
             "'in 300 vehicles'.", ""]
    for scenario, info in doc["test_sets"].items():
        lines.append(f"- {scenario}: {info['n_abnormal']} abnormal + {info['n_normal']} normal test vehicles "
                     f"from `{info['run']}` (qualifying in the test split: "
                     f"{info['available']['test_abnormal']} abnormal, "
                     f"{info['available']['test_normal']} normal)")
    for s in doc["skipped"]:
        lines.append(f"- skipped {s['scenario']} {s['predictor']}: {s['why']}")
    for note in doc["notes"]:
        lines.append(f"- {note}")
    lines.append("")
    lines += goals_section(doc)
    for kind in KINDS:
        lines += [f"## {DETECTOR_LABELS[kind]}", "",
                  "| model | figure | " + " | ".join(f"highway {n}" for n in NOISE_LEVELS) + " | "
                  + " | ".join(f"urban {n}" for n in NOISE_LEVELS) + " |",
                  "|---|---|" + "---|" * (2 * len(NOISE_LEVELS))]
        for p in PREDICTORS:
            if not any(key[1] == p for key in cells):
                continue
            for figure, label in figures:
                row = [PREDICTOR_LABELS[p] if figure == "detected" else "", label]
                for scenario in SCENARIOS:
                    for n in NOISE_LEVELS:
                        cell = cells.get((scenario, p, kind, n))
                        ours = "" if cell is None else _fmt(cell[figure], figure)
                        if cell is not None and figure == "false_alarms":
                            ours += f" ({cell['fa_abnormal']}+{cell['fa_normal']})"
                        paper = paper_figure(kind, p, figure, scenario, n)
                        text = f"**{ours}**" if ours else "·"
                        if paper is not None:
                            text += f" ({_fmt(paper, figure)})"
                        row.append(text)
                lines.append("| " + " | ".join(row) + " |")
        lines.append("")
    lines += ["False alarms are shown as total (abnormal before switch + normal).", ""]
    study = doc.get("horizon_study") or []
    if study:
        lines += ["## Sensitivity: prediction horizon h (not PROTOCOL's h = 1; nothing shipped)", "",
                  "Each h calibrated and scored like the tables above, on point h of the prediction made "
                  "2 h samples earlier. f, g: (mean, SD) of the errors in metres.", "",
                  "| scenario | predictor | h | noise | f | g | detector | detected | false alarms | ADD "
                  "| rate |",
                  "|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in study:
            h = r["horizon_points"]
            lines.append(f"| {r['scenario']} | {r['predictor']} | {h} ({MODEL_STEP_S * h:.1f} s) "
                         f"| {r['noise_level']} | {r['f'][0]:.3f}, {r['f'][1]:.3f} "
                         f"| {r['g'][0]:.3f}, {r['g'][1]:.3f} "
                         f"| {DETECTOR_LABELS[r['detector']]} | {r['detected']}/{r['n_abnormal']} "
                         f"| {r['false_alarms']} ({r['fa_abnormal']}+{r['fa_normal']}) "
                         f"| {_fmt(r['add_samples'], 'add_samples')} "
                         f"| {_fmt(r['detection_rate'], 'detection_rate')} |")
        lines.append("")
    return "\n".join(lines)


def plots(doc: dict[str, Any], out_dir: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    for scenario, ex in doc["example"].items():
        fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
        for ax, which in zip(axes, ("abnormal", "normal"), strict=True):
            item = ex.get(which)
            if item is None:
                ax.set_axis_off()
                continue
            ax.plot(item["steps"], item["stat"], lw=1.2, label="$W_n$")
            ax.axhline(ex["threshold"], color="tab:red", ls="--", lw=1,
                       label=f"threshold b = {ex['threshold']:.2f}")
            if which == "abnormal":
                ax.axvline(item["switch_step"], color="tab:green", lw=1,
                           label=f"switch (step {item['switch_step']})")
                ax.axvline(item["first_alarm"], color="tab:orange", lw=1, ls=":",
                           label=f"first alarm (delay {item['delay']} samples)")
                ax.set_title(f"abnormal vehicle {item['vid']}: detected")
            else:
                ax.set_title(f"normal vehicle {item['vid']}: {item['alarms']} alarms")
            ax.set_xlabel("10 Hz step")
            ax.set_ylabel("statistic $W_n$")
            ax.legend(fontsize=8, loc="upper left")
        fig.suptitle(f"{scenario}, {PREDICTOR_LABELS[ex['predictor']]}, "
                     f"{DETECTOR_LABELS[ex['detector']]}, noise 0")
        fig.tight_layout()
        name = "detection-statistic.png" if scenario == "highway" else f"detection-statistic-{scenario}.png"
        path = out_dir / name
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    if doc["alpha_sweep"]:
        fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
        for scenario, by_pred in doc["alpha_sweep"].items():
            p = _best(list(by_pred))
            sw = by_pred[p]
            for kind in KINDS:
                ls = "-" if scenario == "highway" else "--"
                rate = [np.nan if r is None else 100 * r for r in sw[kind]["detection_rate"]]
                axes[0].semilogx(sw["alpha"], rate, ls, marker="o", ms=3,
                                 label=f"{scenario} {DETECTOR_LABELS[kind]}")
                axes[1].semilogx(sw["alpha"], sw[kind]["false_alarms"], ls, marker="o", ms=3,
                                 label=f"{scenario} {DETECTOR_LABELS[kind]}")
        axes[0].set_ylabel("detection rate (%)")
        axes[1].set_ylabel("false alarms (of 600 vehicles)")
        for ax in axes:
            ax.set_xlabel("alpha")
            ax.invert_xaxis()
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
        fig.suptitle("noise 0, best shipped predictor: detection against the false-alarm budget alpha")
        fig.tight_layout()
        path = out_dir / "detection-alpha.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    return written


def merge_scenario(old: dict[str, Any], new: dict[str, Any], scenario: str,
                   predictor: str | None = None) -> dict[str, Any]:
    """`old` (a detection.json) with every entry of `scenario` (of `predictor` only, when given)
    replaced by those of `new` (pure). With a predictor, the horizon study of the scenario is
    replaced only when `new` has one (it is made for the scenario's best predictor)."""
    if old.get("alpha") != new["alpha"]:
        raise ValueError(f"the existing report is at alpha {old.get('alpha')}, not {new['alpha']}")

    def replaced(x: dict[str, Any]) -> bool:
        return x.get("scenario") == scenario and predictor in (None, x.get("predictor"))

    out = dict(new)
    for key in ("results", "skipped"):
        out[key] = [x for x in old.get(key, []) if not replaced(x)] + new.get(key, [])
    new_study = new.get("horizon_study", [])
    study_replaced = predictor is None or any(x.get("scenario") == scenario for x in new_study)
    out["horizon_study"] = [x for x in old.get("horizon_study", [])
                            if not (study_replaced and x.get("scenario") == scenario)] + new_study
    prefix = scenario if predictor is None else f"{scenario} {predictor}"
    kept = [n for n in old.get("notes", []) if not n.startswith(prefix)]
    out["notes"] = kept + [n for n in new.get("notes", []) if n not in kept]
    out["test_sets"] = {**{k: v for k, v in old.get("test_sets", {}).items() if k != scenario},
                        **new.get("test_sets", {})}
    sweep = {k: v for k, v in old.get("alpha_sweep", {}).items() if k != scenario}
    if predictor is not None:
        old_sweep = old.get("alpha_sweep", {}).get(scenario, {})
        sweep[scenario] = {p: v for p, v in old_sweep.items() if p != predictor}
    for sc, by_predictor in new.get("alpha_sweep", {}).items():
        sweep[sc] = {**sweep.get(sc, {}), **by_predictor}
    out["alpha_sweep"] = sweep
    order = {sc: i for i, sc in enumerate(SCENARIOS)}
    for key in ("test_sets", "alpha_sweep"):  # the scenarios in their usual order, whichever was updated
        out[key] = dict(sorted(out[key].items(), key=lambda kv: order.get(kv[0], len(order))))
    out["results"].sort(key=lambda r: order.get(r["scenario"], len(order)))
    out["horizon_study"].sort(key=lambda r: order.get(r["scenario"], len(order)))
    return out


def run_all(args) -> int:
    only = getattr(args, "update_scenario", None)
    out_json = Path(args.json) if args.json else REPORTS_DIR / "detection.json"
    previous = None
    if only:  # checked before the (long) grid, not after it
        from services.cli import CliError

        if not out_json.is_file():
            raise CliError(f"--update-scenario: no {out_json} to update; run --all once")
        try:
            previous = json.loads(out_json.read_text())
        except (ValueError, UnicodeDecodeError) as exc:
            raise CliError(f"--json: {out_json} is not a detection report to update ({exc})") from None
        if not isinstance(previous, dict) or not isinstance(previous.get("results"), list):
            raise CliError(f"--json: {out_json} is not a detection report to update (no results list)")
        if previous.get("alpha") != args.alpha:
            raise CliError(f"--alpha: the existing report is at alpha {previous.get('alpha')}, "
                           f"not {args.alpha}")
    only_predictor = getattr(args, "update_predictor", None)
    doc = grid(scenarios=(only,) if only else SCENARIOS, alpha=args.alpha,
               **({"predictors": (only_predictor,)} if only_predictor else {}))
    horizons = tuple(getattr(args, "horizons", None) or (1, 5))
    study: list[dict[str, Any]] = []
    for scenario in doc["test_sets"]:
        usable = [r["predictor"] for r in doc["results"] if r["scenario"] == scenario]
        if previous is not None and only_predictor:
            # the study and the example plot are the scenario's best predictor's: redo them only
            # when that is the predictor updated
            usable += [r["predictor"] for r in previous.get("results", []) if r["scenario"] == scenario]
            if not usable or _best(usable) != only_predictor:
                doc["example"].pop(scenario, None)
                continue
        if len(horizons) > 1:
            study += horizon_study(scenario, _best(usable), horizons, STUDY_NOISE_LEVELS, alpha=args.alpha)
    doc["horizon_study"] = study
    # with --json elsewhere, the markdown and the plots go beside it: the shipped reports/ stay
    # as they are (they would no longer match reports/detection.json)
    out_dir = REPORTS_DIR if args.json is None else out_json.parent
    out_md = out_dir / "detection.md" if args.json is None else out_json.with_suffix(".md")
    out_dir.mkdir(parents=True, exist_ok=True)
    if previous is not None:
        doc = merge_scenario(previous, doc, only, only_predictor)
    slim = {k: v for k, v in doc.items() if k != "example"}  # the example traces live in the plot
    write_json(out_json, slim)
    write_atomic(out_md, markdown(doc))
    written = plots(doc, out_dir)
    for s in doc["skipped"]:
        print(f"skipped {s['scenario']} {s['predictor']}: {s['why']}")
    for note in doc["notes"]:
        print(note)
    print(f"wrote {out_json}, {out_md}" + "".join(f", {p}" for p in written))
    return 0
