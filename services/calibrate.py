"""Fit the detectors' distributions from prediction errors: `hvwatch calibrate` (PROTOCOL §4).

Per noise level 0-4 (noise changes f and g, not the switch, paper §4.3.4):

- f = N(mu0, sigma0): mean and SD of every valid error of the normal VALIDATION vehicles.
- g = N(mu1, sigma1): mean and SD of the errors at or after the switch of the abnormal TRAINING
  vehicles (`services.errors.detection_vehicle_sets`).
- CuSum: (mu0, sigma0, mu1, sigma1).
- MCuSum: M = 4 candidates around g, as the paper's §5.2.2 does: two perturbations of mu1 and two
  of sigma1, every combination (mu1 + a_i, sigma1 + c_j), i, j in {1, 2}; each perturbation is
  Gaussian noise of SD `MCUSUM_NOISE_SD` = 0.15 drawn until its magnitude is < 0.3
  (`numpy.random.default_rng([MCUSUM_SEED, noise_level])`), so the candidates are reproducible.
  A perturbation is also drawn again until its candidate is valid: a sigma of at least half of
  sigma1 (a perturbation of -0.29 would otherwise make a small sigma1 vanish or turn negative), a
  mean above 0 (errors are distances). Drawn so, not clamped: clamping made two of the four
  candidates equal wherever both sigma draws fell below the floor (every shipped noise-1
  calibration), leaving three, while b = log(M / alpha) still counts four.
- GLRT: the minimum changes nu_m = `GLRT_FRACTION` x (mu1 - mu0) and
  delta_m = `GLRT_FRACTION` x max(sigma1 - sigma0, 0), with GLRT_FRACTION = 0.5 (the GLRT knows
  only that the change is at least half the one seen in training), floored at `NU_M_FLOOR_M`
  (a degenerate fit with mu1 <= mu0 would otherwise give a GLRT that never detects); window
  m = `services.detectors.GLRT_DEFAULT_WINDOW`. At noise >= 1 every shipped calibration has
  mu1 - mu0 below 2 cm, so the floor binds there (nu_m = 1 cm, up to 5x half the change): harmless
  for the statistic, whose nu_k = max(mean |e - mu0|, nu_m) and mean |e - mu0| ~ 0.8 sigma0 >> 1 cm.
- Known and left (it would change every MCuSum figure): the draws are seeded by (`MCUSUM_SEED`, noise
  level) alone, so every calibration gets the same perturbations at a level; at level 3 the two
  sigma perturbations are within 2 mm of each other, two nearly equal pairs of candidates while b
  counts four (conservative: a higher threshold than the candidates' spread needs).

File `models/artifacts/<scenario>-<predictor>.detector.json` (schema "hvwatch.detector/1"):

    {"schema": "hvwatch.detector/1", "scenario": S, "predictor": P,
     "error": "...definition...", "horizon_points": 1,
     "data": {"run": DIR, "run_scenario", "run_seed", "minutes", "n_rows", "split",
              "perception_seed", "predictor_sha256", "f_vehicles", "g_vehicles"},
     "choices": {"f": ..., "g": ..., "mcusum": ..., "glrt": ...},
     "noise_levels": {"0": {
         "f": {"mu", "sigma", "n_samples", "n_vehicles"},
         "g": {"mu", "sigma", "n_samples", "n_vehicles"},
         "cusum": {"mu0", "sigma0", "mu1", "sigma1"},
         "mcusum": {"mu0", "sigma0", "candidates": [[mu, sigma] x 4]},
         "glrt": {"mu0", "sigma0", "nu_m", "delta_m", "window"}}, "1": ..., ...}}

`hvwatch calibrate` writes that file only from the standard run (no --data: how the shipped files are
regenerated); a fit on `--data DIR` goes to `--out PATH` and nowhere else (`output_path`).

`services.detectors.build_detector(kind, doc["noise_levels"][str(level)], alpha)` builds a
detector from one level's section; `load_detector` here does the file part.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from services.cli import NOISE_LEVELS
from services.detectors import GLRT_DEFAULT_WINDOW, Detector, build_detector
from services.files import write_json
from services.settings import artifacts_dir

if TYPE_CHECKING:
    from services.errors import VehicleSets

SCHEMA = "hvwatch.detector/1"
MCUSUM_SEED = 0
MCUSUM_NOISE_SD = 0.15
MCUSUM_NOISE_MAX = 0.3
MCUSUM_SIGMA_FLOOR = 0.5  # of sigma1
GLRT_FRACTION = 0.5
NU_M_FLOOR_M = 0.01
SIGMA_FLOOR_M = 1e-3  # a fitted SD is never below 1 mm (all-equal errors would give 0)


def detector_path(scenario: str, predictor: str, artifacts: Path | None = None) -> Path:
    """The calibration file, in `artifacts` or else the settings' folder (HVWATCH_ARTIFACTS_DIR)."""
    folder = artifacts_dir() if artifacts is None else Path(artifacts)
    return folder / f"{scenario}-{predictor}.detector.json"


class DetectorFileError(ValueError):
    """A detector calibration file that is unreadable or malformed; the message names the file."""


def load_detector_doc(scenario: str, predictor: str, artifacts: Path | None = None) -> dict[str, Any]:
    path = detector_path(scenario, predictor, artifacts)
    if not path.is_file():
        raise FileNotFoundError(f"no detector calibration {path}; run `hvwatch calibrate "
                                f"--scenario {scenario} --predictor {predictor}`")
    try:
        doc = json.loads(path.read_text())
    except ValueError as exc:  # bad JSON or not UTF-8
        raise DetectorFileError(f"{path}: not readable JSON ({exc})") from None
    if not isinstance(doc, dict):
        raise DetectorFileError(f"{path}: not a JSON object")
    if doc.get("schema") != SCHEMA:
        raise DetectorFileError(f"{path}: schema {doc.get('schema')!r} is not {SCHEMA!r}")
    if not isinstance(doc.get("noise_levels"), dict):
        raise DetectorFileError(f"{path}: noise_levels is not an object of noise level sections")
    made_for = (doc.get("scenario", scenario), doc.get("predictor", predictor))  # (older files: unsaid)
    if made_for != (scenario, predictor):  # another model's errors: its f and g mean nothing here
        raise DetectorFileError(f"{path}: the calibration of {made_for[0]}-{made_for[1]}, not of "
                                f"{scenario}-{predictor} (a file copied under another name?)")
    return doc


def load_detector(scenario: str, predictor: str, kind: str, noise_level: int, alpha: float,
                  artifacts: Path | None = None) -> Detector:
    """The shipped detector of (scenario, predictor) for one noise level and alpha."""
    doc = load_detector_doc(scenario, predictor, artifacts)
    section = doc["noise_levels"].get(str(int(noise_level)))
    if section is None:
        raise ValueError(f"detector calibration of {scenario}-{predictor} has no noise level {noise_level}")
    try:
        return build_detector(kind, section, alpha)
    except (ValueError, TypeError, AttributeError, IndexError) as exc:  # a section of the wrong shape
        raise DetectorFileError(f"{detector_path(scenario, predictor, artifacts)}: noise level "
                                f"{noise_level}: {exc}") from None


# ------------------------------------------------------------------------------------------- fitting


def fit_gaussian(errors: np.ndarray) -> dict[str, float | int]:
    x = np.asarray(errors, dtype=np.float64)
    x = x[np.isfinite(x)]
    if len(x) < 2:
        raise ValueError(f"need at least 2 errors to fit a Gaussian, got {len(x)}")
    sigma = max(float(x.std(ddof=1)), SIGMA_FLOOR_M)
    return {"mu": float(x.mean()), "sigma": sigma, "n_samples": int(len(x))}


def _small_noise(rng: np.random.Generator, n: int, above: float) -> np.ndarray:
    """n draws of N(0, MCUSUM_NOISE_SD) with |e| < MCUSUM_NOISE_MAX and e > `above`."""
    out: list[float] = []
    while len(out) < n:
        e = float(rng.normal(0.0, MCUSUM_NOISE_SD))
        if abs(e) < MCUSUM_NOISE_MAX and e > above:
            out.append(e)
    return np.asarray(out)


def mcusum_candidates(mu1: float, sigma1: float, noise_level: int) -> list[list[float]]:
    rng = np.random.default_rng([MCUSUM_SEED, int(noise_level)])
    d_mu = _small_noise(rng, 2, above=-mu1)  # candidate mean > 0
    d_sigma = _small_noise(rng, 2, above=(MCUSUM_SIGMA_FLOOR - 1.0) * sigma1)  # sigma >= floor sigma1
    return [[float(mu1 + a), float(sigma1 + c)] for a in d_mu for c in d_sigma]


def level_section(f_errors: np.ndarray, g_errors: np.ndarray, noise_level: int,
                  n_f_vehicles: int, n_g_vehicles: int) -> dict[str, Any]:
    """One noise level's detector parameters from the f and g error samples (pure)."""
    f = fit_gaussian(f_errors)
    g = fit_gaussian(g_errors)
    mu0, s0, mu1, s1 = f["mu"], f["sigma"], g["mu"], g["sigma"]
    return {
        "f": {**f, "n_vehicles": int(n_f_vehicles)},
        "g": {**g, "n_vehicles": int(n_g_vehicles)},
        "cusum": {"mu0": mu0, "sigma0": s0, "mu1": mu1, "sigma1": s1},
        "mcusum": {"mu0": mu0, "sigma0": s0, "candidates": mcusum_candidates(mu1, s1, noise_level)},
        "glrt": {"mu0": mu0, "sigma0": s0, "nu_m": max(GLRT_FRACTION * (mu1 - mu0), NU_M_FLOOR_M),
                 "delta_m": GLRT_FRACTION * max(s1 - s0, 0.0), "window": GLRT_DEFAULT_WINDOW},
    }


CHOICES = {
    "f": "Gaussian mean/SD (ddof 1) of every valid error of the normal validation vehicles",
    "g": "Gaussian mean/SD (ddof 1) of the errors at or after the switch of abnormal training vehicles",
    "mcusum": (f"M = 4: (mu1 + a_i, sigma1 + c_j), i, j in {{1, 2}}; a, c ~ N(0, {MCUSUM_NOISE_SD}) "
               f"drawn until |.| < {MCUSUM_NOISE_MAX} and the candidate has sigma >= {MCUSUM_SIGMA_FLOOR} "
               f"sigma1 and mu > 0, rng seed [{MCUSUM_SEED}, noise level]"),
    "glrt": (f"nu_m = {GLRT_FRACTION} (mu1 - mu0) (>= {NU_M_FLOOR_M} m), delta_m = {GLRT_FRACTION} "
             f"max(sigma1 - sigma0, 0), window = {GLRT_DEFAULT_WINDOW} samples"),
}


def calibration_doc(run, scenario: str, predictor: str, series_by_level: dict[int, Any],
                    sets, horizon_points: int = 1) -> dict[str, Any]:
    """The detector JSON from per-noise-level error series (`services.errors.ErrorSeries`)."""
    from services.errors import PERCEPTION_SEED, predictor_fingerprint

    levels: dict[str, Any] = {}
    for level, series in sorted(series_by_level.items()):
        f_series = series.select(sets.calib_normal)
        g_series = series.select(sets.calib_abnormal)
        f_errors, _ = f_series.pre_post_switch()
        _, g_errors = g_series.pre_post_switch()
        levels[str(level)] = level_section(f_errors, g_errors, level, len(f_series), len(g_series))
    return {
        "schema": SCHEMA,
        "scenario": scenario,
        "predictor": predictor,
        "error": "e_n = ||Z(n) - mu||: Z the fused observation at sample n, mu the first predicted point "
                 "(h = 1 model step, 0.2 s) of the prediction made at n - 2; metres",
        "horizon_points": int(horizon_points),
        "data": {
            "run": run.label, "run_scenario": run.meta.get("scenario"), "run_seed": run.meta.get("seed"),
            "minutes": run.meta.get("minutes"), "n_rows": run.meta.get("n_rows"),
            "split": "models.dataset.run_split (by id, stratified by kind, seed 0): f on validation normals, "
                     "g on training abnormals",
            "perception_seed": PERCEPTION_SEED,
            "predictor_sha256": predictor_fingerprint(scenario, predictor),
            "f_vehicles": len(sets.calib_normal), "g_vehicles": len(sets.calib_abnormal),
        },
        "choices": CHOICES,
        "noise_levels": levels,
    }


def calibration_sets(run) -> VehicleSets:
    """The run's `services.errors.VehicleSets`, or ValueError when it lacks the vehicles f or g needs."""
    from services.errors import detection_vehicle_sets

    sets = detection_vehicle_sets(run)
    if not sets.calib_normal or not sets.calib_abnormal:
        raise ValueError(f"{run.path}: calibration needs normal validation and abnormal training vehicles "
                         f"(have {len(sets.calib_normal)} and {len(sets.calib_abnormal)})")
    return sets


def calibrate(run, scenario: str, predictors: list[str], noise_levels=NOISE_LEVELS, *, progress: bool = True,
              artifacts: Path | None = None, cache_dir: Path | None = None, horizon_points: int = 1,
              write: bool = True) -> dict[str, dict[str, Any]]:
    """Calibrate several predictors of one scenario on one run; returns (and with `write`, ships) the docs.

    `horizon_points` > 1 calibrates on errors of point h of the prediction made 2 h samples earlier
    (a sensitivity study only: the service and the shipped files use h = 1)."""
    from services.errors import error_series

    sets = calibration_sets(run)
    by_predictor: dict[str, dict[int, Any]] = {p: {} for p in predictors}
    for level in noise_levels:
        series = error_series(run, scenario, predictors, level, sets.all(), progress=progress,
                              cache_dir=cache_dir, horizon_points=horizon_points)
        for p in predictors:
            by_predictor[p][level] = series[p]
    docs = {}
    for p in predictors:
        doc = calibration_doc(run, scenario, p, by_predictor[p], sets, horizon_points)
        if write:
            write_json(detector_path(scenario, p, artifacts), doc)
        docs[p] = doc
    return docs


def resolve_run(scenario: str, data: str | None):
    """The run at `data` (default: the scenario's standard run). A run of the OTHER built-in scenario
    is refused (`--data` naming it): its cells would be filed under `scenario`; a user's own network
    (any other name) is what `--data` is for."""
    from loadtest.simulate import load_run, standard_run
    from services.cli import SCENARIOS, CliError

    run_ = load_run(data if data else standard_run(scenario))
    run_scenario = run_.meta.get("scenario")
    if data and run_scenario in SCENARIOS and run_scenario != scenario:
        raise CliError(f"--data: {data} is a {run_scenario} run, not --scenario {scenario}")
    return run_


def output_path(scenario: str, predictor: str, data: str | None, out: str | None) -> Path:
    """Where `hvwatch calibrate` writes: --out when given; else, from the standard run (no --data),
    the shipped file that the service and eval-detect load. A fit on --data needs --out: it went over
    the shipped, git-tracked calibration without a word. Asked for always with --data, not only for
    a run other than the standard one: a folder cannot be told to be the standard run (a copy, or one
    simulated again elsewhere), and the shipped files are regenerated without --data."""
    from services.cli import CliError

    if out is not None:
        return Path(out)
    if data:
        raise CliError(f"--out: a calibration fitted on --data {data} is not written over the shipped "
                       f"{detector_path(scenario, predictor)}; name the file to write with --out PATH "
                       "(without --data, the shipped one is regenerated from the standard run)")
    return detector_path(scenario, predictor)


def run(args) -> int:
    """`hvwatch calibrate --scenario S --predictor P [--data DIR --out PATH]`."""
    from services.cli import CliError
    from services.errors import predictor_artifact, predictor_available, run_lane_width_note

    if not predictor_available(args.scenario, args.predictor):
        raise CliError(f"--predictor: {args.predictor} has no shipped model for {args.scenario} "
                       f"({predictor_artifact(args.scenario, args.predictor)} is missing)")
    run_ = resolve_run(args.scenario, args.data)
    # what is wrong with --data is said first (a damaged run, too few vehicles), then a missing
    # --out: both before the error series, the long part
    try:
        calibration_sets(run_)
    except ValueError as exc:  # a run without the vehicles a calibration needs: the flag that named it
        raise CliError(f"--data: {exc}" if args.data else str(exc)) from None
    out = output_path(args.scenario, args.predictor, args.data, getattr(args, "out", None))
    note = run_lane_width_note(run_, args.scenario, args.predictor)
    if note is not None:
        print(note, file=sys.stderr)
    doc = calibrate(run_, args.scenario, [args.predictor], write=False)[args.predictor]
    write_json(out, doc)
    print(f"wrote {out}")
    print(f"{'noise':>5} {'mu0':>6} {'sigma0':>6} {'n_f':>8} {'mu1':>6} {'sigma1':>6} {'n_g':>8}")
    for level, sec in doc["noise_levels"].items():
        f, g = sec["f"], sec["g"]
        print(f"{level:>5} {f['mu']:6.3f} {f['sigma']:6.3f} {f['n_samples']:8d} "
              f"{g['mu']:6.3f} {g['sigma']:6.3f} {g['n_samples']:8d}")
    return 0
