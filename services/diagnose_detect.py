"""`hvwatch diagnose-detect`: evidence for why the detectors false-alarm (reports/detection-diagnosis.md).

Two studies on a run (default: the scenario's standard run), PROTOCOL §4's vehicle sets, noise 0, h = 1:

1. False-alarm causes. For every normal test vehicle whose first alarm (the shipped predictor and
   detector, scored as `hvwatch eval-detect`) is a false one, the extreme ground-truth longitudinal
   acceleration (`speed_mps` differences) in the `CAUSE_WINDOW_S` before the alarm, classed as hard
   braking (< `HARD_BRAKE_MPS2`), braking (< `BRAKE_MPS2`), accelerating (> `ACCEL_MPS2`) or none,
   beside the same classes over every sample of the normal test vehicles (the base rate).
2. A kinematic reference. The 0.2 s error of least-squares polynomial extrapolations of each
   vehicle's ground-truth 5 Hz history (`KINEMATIC`: constant velocity over 5 points, as `models.cv`;
   constant acceleration over 4 points), with the timing of `services.errors` (e_n from the window
   that ends at n - 2), f and g fitted on the calibration vehicles as `services.calibrate` does, and
   CuSum scored as `eval-detect`. No predictor is involved: it shows what 0.2 s errors of this traffic
   allow a Gaussian CuSum, however good the predictor is at extrapolating motion.

Pure cores (`acceleration_class`, `polynomial_errors_m`, `ground_truth_series`) and one thin `run`.
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np

from api.schemas import STEP_S
from services.errors import ErrorSeries
from services.files import write_atomic, write_json
from services.paths import REPORTS_DIR
from services.windows import HIST_POINTS, STEP_STRIDE

CAUSE_WINDOW_S = 1.5
HARD_BRAKE_MPS2 = -3.0
BRAKE_MPS2 = -1.0
ACCEL_MPS2 = 1.0
CLASSES = ("hard braking", "braking", "accelerating", "none")
# name -> (polynomial degree, history points fitted); the extrapolation is one 5 Hz point ahead
KINEMATIC = {"constant velocity (5 points)": (1, 5), "constant acceleration (4 points)": (2, 4)}


# ------------------------------------------------------------------------------------ pure cores


def acceleration_class(min_accel_mps2: np.ndarray, max_accel_mps2: np.ndarray) -> np.ndarray:
    """Index into `CLASSES` per sample, the first that applies: hard braking, braking, accelerating."""
    lo, hi = np.asarray(min_accel_mps2), np.asarray(max_accel_mps2)
    return np.select([lo < HARD_BRAKE_MPS2, lo < BRAKE_MPS2, hi > ACCEL_MPS2], [0, 1, 2], default=3)


def polynomial_errors_m(xy_m: np.ndarray, degree: int, points: int) -> np.ndarray:
    """0.2 s errors of one vehicle's contiguous 10 Hz track xy_m [L, 2]: e[j] for sample j uses the
    5 Hz history ending at j - 2 (`HIST_POINTS` points), fitted by a least-squares polynomial of
    `degree` over its last `points` points and extrapolated one point. NaN where the history is short."""
    length = len(xy_m)
    errors = np.full(length, np.nan)
    first = (HIST_POINTS - 1) * STEP_STRIDE + STEP_STRIDE  # 3 s of history, then the 0.2 s horizon
    if length <= first:
        return errors
    samples = np.arange(first, length)
    t0 = samples - STEP_STRIDE
    hist = xy_m[t0[:, None] + STEP_STRIDE * np.arange(-(points - 1), 1)[None, :]]   # [W, points, 2]
    t = np.arange(-(points - 1), 1, dtype=np.float64)
    fit = np.linalg.pinv(np.vander(t, degree + 1))                                 # [degree+1, points]
    coef = np.einsum("cp,wpd->wcd", fit, hist)
    ahead = np.vander(np.array([1.0]), degree + 1)[0]
    pred = np.einsum("c,wcd->wd", ahead, coef)
    errors[samples] = np.linalg.norm(pred - xy_m[samples], axis=-1)
    return errors


def ground_truth_series(vehicle_ids: list[str], tracks: dict[str, tuple[np.ndarray, np.ndarray]],
                        kind: dict[str, int], switch: dict[str, int], degree: int, points: int
                        ) -> ErrorSeries:
    """`ErrorSeries` of polynomial extrapolation errors; tracks: id -> (steps [L], xy [L, 2]), contiguous."""
    errs, starts, lengths = [], [], []
    for v in vehicle_ids:
        steps, xy = tracks[v]
        errs.append(polynomial_errors_m(xy, degree, points))
        starts.append(int(steps[0]))
        lengths.append(len(steps))
    offset = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    return ErrorSeries(
        vehicle_ids=np.asarray(vehicle_ids, dtype=str),
        kind=np.asarray([kind[v] for v in vehicle_ids], dtype=np.int8),
        switch_step=np.asarray([switch[v] for v in vehicle_ids], dtype=np.int64),
        start_step=np.asarray(starts, dtype=np.int64),
        offset=offset,
        errors=np.concatenate(errs) if errs else np.zeros(0),
    )


# ------------------------------------------------------------------------------------- the studies


def _tracks(run, ids: list[str]) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """id -> (steps, xy [L, 2], speed [L]) of the ground truth, in step order."""
    names = np.asarray(run.vehicle_ids).astype(str)
    wanted = np.isin(names[run.vid_code], np.asarray(ids, dtype=str))
    rows = np.flatnonzero(wanted)
    rows = rows[np.lexsort((run.step[rows], run.vid_code[rows]))]
    codes = run.vid_code[rows]
    cut = np.flatnonzero(np.diff(codes)) + 1
    out = {}
    for part in np.split(rows, cut):
        if part.size:
            xy = np.stack([run.x_m[part], run.y_m[part]], axis=-1).astype(np.float64)
            out[str(names[run.vid_code[part[0]]])] = (run.step[part].astype(np.int64), xy,
                                                      run.speed_mps[part].astype(np.float64))
    return out


def _window_extremes(steps: np.ndarray, speed: np.ndarray, at: np.ndarray, window: int
                     ) -> tuple[np.ndarray, np.ndarray]:
    """min/max acceleration over the `window` samples up to each step in `at` (one vehicle)."""
    accel = np.diff(speed) / STEP_S                           # accel[i] is at steps[i + 1]
    lo, hi = np.full(len(at), 0.0), np.full(len(at), 0.0)
    for k, s in enumerate(at):
        sel = (steps[1:] > s - window) & (steps[1:] <= s)
        if sel.any():
            lo[k], hi[k] = accel[sel].min(), accel[sel].max()
    return lo, hi


def false_alarm_causes(run, scenario: str, predictor: str, detector_kind: str, alpha: float,
                       sets, tracks: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]],
                       progress: bool) -> dict[str, Any]:
    from services.calibrate import load_detector
    from services.errors import error_series
    from services.eval_detect import first_alarms_at, statistic_paths

    detector = load_detector(scenario, predictor, detector_kind, 0, alpha)
    series = error_series(run, scenario, [predictor], 0, sets.all(), progress=progress)[predictor]
    series = series.select(sets.test_normal)
    vids, steps = first_alarms_at(series, statistic_paths(series, detector), detector.threshold)
    window = int(round(CAUSE_WINDOW_S / STEP_S))
    counts = np.zeros(len(CLASSES), dtype=np.int64)
    for v, s in zip(vids.astype(str), steps, strict=True):
        st, _xy, speed = tracks[v]
        lo, hi = _window_extremes(st, speed, np.array([s]), window)
        counts[acceleration_class(lo, hi)[0]] += 1
    base = np.zeros(len(CLASSES), dtype=np.int64)
    for v in (v for v in sets.test_normal if v in tracks):
        st, _xy, speed = tracks[v]
        lo, hi = _window_extremes(st, speed, st[::10], window)  # every second: enough for a base rate
        base += np.bincount(acceleration_class(lo, hi), minlength=len(CLASSES))
    return {
        "predictor": predictor, "detector": detector_kind, "alpha": alpha,
        "normal_vehicles": len(sets.test_normal), "normal_with_false_alarm": int(len(vids)),
        "false_alarms_by_class": dict(zip(CLASSES, counts.tolist(), strict=True)),
        "base_rate_by_class": {c: round(float(n / max(1, base.sum())), 4)
                               for c, n in zip(CLASSES, base, strict=True)},
    }


def kinematic_reference(run, sets, tracks: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]],
                        alpha: float) -> list[dict[str, Any]]:
    from models.dataset import switch_steps
    from services.calibrate import fit_gaussian
    from services.detectors import build_detector
    from services.errors import vehicle_kinds
    from services.eval_detect import evaluate, scored_truth

    names = np.asarray(run.vehicle_ids).astype(str).tolist()
    kinds, sw = vehicle_kinds(run), switch_steps(run)
    kind = {v: int(kinds[i]) for i, v in enumerate(names)}
    switch = {v: int(sw[i]) for i, v in enumerate(names)}
    positions = {v: (st, xy) for v, (st, xy, _s) in tracks.items()}
    ids = [v for v in sets.all() if v in positions]
    truth = scored_truth(run, sets)
    out = []
    for label, (degree, points) in KINEMATIC.items():
        series = ground_truth_series(ids, positions, kind, switch, degree, points)
        f_err = series.select(sets.calib_normal).errors
        calib_g = series.select(sets.calib_abnormal)
        _pre, g_err = calib_g.pre_post_switch()
        f, g = fit_gaussian(f_err), fit_gaussian(g_err)
        detector = build_detector("cusum", {"mu0": f["mu"], "sigma0": f["sigma"], "mu1": g["mu"],
                                            "sigma1": g["sigma"]}, alpha)
        scored = evaluate(series.select(truth.keys()), truth, detector, alpha)
        out.append({"reference": label, "f": f, "g": g, "cusum": scored})
    return out


# ------------------------------------------------------------------------------------------ I/O


def markdown(doc: dict[str, Any]) -> str:
    lines = ["# Why the detectors false-alarm (`hvwatch diagnose-detect`)", "",
             "Noise 0, PROTOCOL §4 vehicle sets of each scenario's standard run, alpha = "
             f"{doc['alpha']:g}, h = 1 (0.2 s). Regenerate: `hvwatch diagnose-detect --all`.", ""]
    for sc, d in doc["scenarios"].items():
        c = d["causes"]
        lines += [f"## {sc}", "",
                  f"### 1. What normal vehicles were doing before their false alarm ({c['predictor']}, "
                  f"{c['detector']})", "",
                  f"{c['normal_with_false_alarm']} of {c['normal_vehicles']} normal test vehicles alarm. "
                  f"Extreme ground-truth acceleration in the {CAUSE_WINDOW_S:g} s before the first alarm, "
                  "beside the same classes over all their samples (one per second):", "",
                  "| class | false alarms | share | base rate |", "|---|---|---|---|"]
        total = max(1, c["normal_with_false_alarm"])
        for cls in CLASSES:
            n = c["false_alarms_by_class"][cls]
            base = 100 * c["base_rate_by_class"][cls]
            lines.append(f"| {cls} | {n} | {100 * n / total:.0f} % | {base:.0f} % |")
        lines += ["", "### 2. Kinematic reference (ground truth, no predictor), CuSum", "",
                  "| extrapolation | f mean / SD (m) | g mean / SD (m) | detected / 300 | false alarms "
                  "(abn. + normal) | ADD |", "|---|---|---|---|---|---|"]
        for r in d["kinematic"]:
            s = r["cusum"]
            add = "–" if s["add_samples"] is None else f"{s['add_samples']:.1f}"
            lines.append(f"| {r['reference']} | {r['f']['mu']:.3f} / {r['f']['sigma']:.3f} | "
                         f"{r['g']['mu']:.3f} / {r['g']['sigma']:.3f} | {s['detected']} | "
                         f"{s['false_alarms']} ({s['fa_abnormal']} + {s['fa_normal']}) | {add} |")
        lines.append("")
    lines += ["## Reading", ""]
    for sc, d in doc["scenarios"].items():
        c = d["causes"]
        n_moving = sum(c["false_alarms_by_class"][k] for k in CLASSES[:3])
        moving = n_moving / max(1, c["normal_with_false_alarm"])
        base = sum(c["base_rate_by_class"][k] for k in CLASSES[:3])
        ca = d["kinematic"][-1]["cusum"]
        lines.append(f"- {sc}: {100 * moving:.0f} % of the false alarms follow braking or accelerating, "
                     f"which fills {100 * base:.0f} % of a normal vehicle's time; the constant-acceleration "
                     f"reference still raises {ca['false_alarms']} false alarms.")
    lines += ["",
              "Normal SUMO (Krauss) drivers change from cruising to braking (up to their 4.5 m/s²) within "
              "one 0.1 s step when a gap closes (often behind an abnormal driver's cut-in), and from "
              "standing to full acceleration at a green light. No extrapolation of the past 3 s "
              "anticipates such an onset, so a normal vehicle's 0.2 s errors come in bursts of several "
              "samples at 5-10 SD of f, and the Gaussian CuSum sums them past b = |log alpha| within a "
              "fraction of a second. Even the constant-acceleration fit on exact positions (every "
              "sample of the ground truth, not only the observed ones), whose f is about half of "
              "MEATP's, alarms on most normal vehicles: the goals (<= 1 false alarm, >= 98 % detected) "
              "need errors with nearly Gaussian tails, which 0.2 s errors of this traffic do not have. "
              "Levers beyond PROTOCOL's defaults: a predictor that reads the leader's gap (sharing) "
              "and anticipates braking, a heavy-tailed f and g, a longer horizon h "
              "(`eval-detect --all --horizons`).", ""]
    return "\n".join(lines)


def run(args) -> int:
    from services.calibrate import resolve_run
    from services.cli import SCENARIOS, CliError
    from services.errors import detection_vehicle_sets, predictor_available

    if args.all and args.data:
        raise CliError("--data: --all studies the scenarios' standard runs; drop --data or --all")
    # the parser leaves --scenario None so that one given with --all, which would be ignored, is
    # refused before the study starts; alone it defaults to highway
    if args.all and args.scenario is not None:
        raise CliError("--scenario: not with --all (it studies both scenarios)")
    scenarios = list(SCENARIOS) if args.all else [args.scenario or "highway"]
    doc: dict[str, Any] = {"alpha": args.alpha, "scenarios": {}}
    for sc in scenarios:
        if not predictor_available(sc, args.predictor):
            raise CliError(f"--predictor: {args.predictor} has no shipped model for {sc}")
        run_ = resolve_run(sc, args.data)
        sets = detection_vehicle_sets(run_)
        if not sets.test_normal:
            raise CliError(f"--data: {run_.path} has no normal test vehicles")
        print(f"diagnose-detect: {sc} on {run_.path}", file=sys.stderr)
        tracks = _tracks(run_, sets.all())  # ground truth of every vehicle both studies read
        doc["scenarios"][sc] = {
            "run": run_.label,
            "causes": false_alarm_causes(run_, sc, args.predictor, args.detector, args.alpha, sets,
                                         tracks, progress=True),
            "kinematic": kinematic_reference(run_, sets, tracks, args.alpha),
        }
    text = markdown(doc)
    print(text)
    if args.json:
        write_json(args.json, doc)
    if args.all:
        write_atomic(REPORTS_DIR / "detection-diagnosis.md", text)
        write_json(REPORTS_DIR / "detection-diagnosis.json", doc)
        print(f"wrote {REPORTS_DIR / 'detection-diagnosis.md'}", file=sys.stderr)
    return 0
