"""Offline prediction-error series (PROTOCOL §4), the input of calibration and detection evaluation.

For each target HV and each 10 Hz sample n: e_n = ‖Z(n) − μ‖, where μ is the first predicted point
(h = 1 model step = 0.2 s) of the prediction made at t0 = n − 2 and Z(n) the fused OBSERVATION of
the target at n (noisy at noise levels 1-4; never ground truth), both in the target frame of t0.

- Inputs: `models.dataset` windows at stride 1 (every sample), i.e. `services.windows` on the
  observed tracks of `loadtest.perception.observe_run`; a prediction exists at t0 when the target
  is observed at t0 and at t0 − 30 (3 s of history). `meatp-noshare` gets its inputs without sharing
  (each vehicle as the CAV nearest it perceives it on its own), every other predictor with sharing
  (fused over all CAVs in range); Z is the fleet's fused observation for every predictor (PROTOCOL
  §2: "the true position Z(t) revealed to the detector is the (noisy) fused observation").
  e_n is missing (NaN) when no prediction was made at n − 2 or the target is not observed at n.
- Predictions: `models.runtime.load_predictor(scenario, predictor, horizon_points=1)`, batched
  over a chunk of windows; the windows of one (noise level, sharing) are built once and fed to every
  predictor that uses them.
- Output per vehicle (`ErrorSeries`): the consecutive steps from its first to its last error,
  errors (metres, NaN where missing), its kind (0 normal, 1 abnormal) and switch step (−1 normal).
- Vehicle sets (`detection_vehicle_sets`): the PROTOCOL split of `models.dataset.run_split`
  (seed 0). Test: 300 abnormal (switched) and 300 normal HVs of the test split, drawn by a seeded
  permutation (all of them if fewer; the caller reports it); a normal vehicle qualifies when it is
  in the run for at least `MIN_NORMAL_SAMPLES` (6.2 s: 3 s of history, the 0.2 s horizon and 3 s
  of errors) so vehicles cut off by the start or end of the simulation do not count. Calibration:
  every normal vehicle of the validation split (f) and every abnormal vehicle of the training split
  (g, post-switch errors; PROTOCOL §4 names no subset).

Cache: `.cache/errors/<key>.npz`, the key over the run's stamp, the predictor's artifact (sha256
of the ONNX, or of `models/cv.py`), the noise level, the sharing, the vehicle ids,
`models.dataset.DATASET_VERSION` and `ERRORS_VERSION`.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.paths import CACHE_DIR
from services.settings import artifacts_dir
from services.windows import STEP_STRIDE

ERRORS_CACHE = CACHE_DIR / "errors"
ERRORS_VERSION = 1
N_TEST_EACH = 300
N_CALIB_ABNORMAL: int | None = None  # every abnormal training vehicle
MIN_NORMAL_SAMPLES = 62
SHARING = {"cv": True, "cslstm": True, "meatp": True, "meatp-noshare": False}
PERCEPTION_SEED = 0


@dataclass(frozen=True)
class ErrorSeries:
    """Prediction errors of V vehicles, flattened: vehicle v owns rows offset[v]:offset[v+1]."""

    vehicle_ids: np.ndarray  # str [V]
    kind: np.ndarray  # int8 [V] 0 normal, 1 abnormal
    switch_step: np.ndarray  # int64 [V], -1 for a normal vehicle
    start_step: np.ndarray  # int64 [V] step of the vehicle's first row (its first error)
    offset: np.ndarray  # int64 [V + 1]
    errors: np.ndarray  # float64 [N] metres, NaN where missing

    def __len__(self) -> int:
        return len(self.vehicle_ids)

    @property
    def lengths(self) -> np.ndarray:
        return np.diff(self.offset)

    def steps_of(self, v: int) -> np.ndarray:
        return self.start_step[v] + np.arange(self.lengths[v])

    def errors_of(self, v: int) -> np.ndarray:
        return self.errors[self.offset[v]:self.offset[v + 1]]

    def row_steps(self) -> np.ndarray:
        """The step of every flat row."""
        owner = np.repeat(np.arange(len(self)), self.lengths)
        return self.start_step[owner] + np.arange(len(self.errors)) - self.offset[owner]

    def matrix(self) -> tuple[np.ndarray, np.ndarray]:
        """(errors [V, T] NaN-padded, valid [V, T]); column j of vehicle v is step start_step[v] + j."""
        t = int(self.lengths.max(initial=0))
        out = np.full((len(self), t), np.nan)
        owner = np.repeat(np.arange(len(self)), self.lengths)
        col = np.arange(len(self.errors)) - self.offset[owner]
        out[owner, col] = self.errors
        return out, np.isfinite(out)

    def select(self, ids: Iterable[str]) -> ErrorSeries:
        """The vehicles `ids` (in that order; an id without errors is dropped)."""
        index = {v: i for i, v in enumerate(self.vehicle_ids.tolist())}
        rows = np.asarray([index[v] for v in ids if v in index], dtype=np.int64)
        lengths = self.lengths[rows]
        offset = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        parts = [self.errors_of(int(r)) for r in rows]
        return ErrorSeries(
            vehicle_ids=self.vehicle_ids[rows], kind=self.kind[rows], switch_step=self.switch_step[rows],
            start_step=self.start_step[rows], offset=offset,
            errors=np.concatenate(parts) if parts else np.zeros(0),
        )

    def pre_post_switch(self) -> tuple[np.ndarray, np.ndarray]:
        """Valid errors of all rows before / at-or-after their vehicle's switch (normal: all 'before')."""
        owner = np.repeat(np.arange(len(self)), self.lengths)
        steps = self.row_steps()
        sw = self.switch_step[owner]
        post = (sw >= 0) & (steps >= sw)
        ok = np.isfinite(self.errors)
        return self.errors[ok & ~post], self.errors[ok & post]

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez(tmp, vehicle_ids=self.vehicle_ids.astype(str), kind=self.kind, switch_step=self.switch_step,
                 start_step=self.start_step, offset=self.offset, errors=self.errors)
        tmp.replace(path)  # atomic: a reader never sees half a file

    @staticmethod
    def load(path: Path) -> ErrorSeries:
        with np.load(path, allow_pickle=False) as z:
            return ErrorSeries(vehicle_ids=z["vehicle_ids"].astype(object), kind=z["kind"],
                               switch_step=z["switch_step"], start_step=z["start_step"], offset=z["offset"],
                               errors=z["errors"])


def series_from_windows(
    vehicle: np.ndarray, t0_step: np.ndarray, errors_m: np.ndarray, valid: np.ndarray,
    vehicle_ids: np.ndarray, vehicle_kind: np.ndarray, switch_step: np.ndarray, horizon_points: int = 1,
) -> ErrorSeries:
    """Assemble per-vehicle series from per-window errors (window at t0 -> error at t0 + 2 h).

    Pure. Vehicles are ordered by id; each gets the consecutive steps from its first to its last
    valid error, NaN where a step had no window or no observation.
    """
    vehicle = np.asarray(vehicle, dtype=np.int64)
    # point h of the prediction made at t0 is for t0 + h model steps of STEP_STRIDE samples each
    step = np.asarray(t0_step, dtype=np.int64) + STEP_STRIDE * int(horizon_points)
    ok = np.asarray(valid, dtype=bool) & np.isfinite(errors_m)
    vehicle, step, err = vehicle[ok], step[ok], np.asarray(errors_m, dtype=np.float64)[ok]
    codes = np.unique(vehicle)
    codes = codes[np.argsort(np.asarray(vehicle_ids)[codes].astype(str), kind="stable")]
    rank = np.full(len(vehicle_ids), -1, dtype=np.int64)
    rank[codes] = np.arange(len(codes))
    first = np.full(len(codes), np.iinfo(np.int64).max)
    last = np.full(len(codes), -1, dtype=np.int64)
    r = rank[vehicle]
    np.minimum.at(first, r, step)
    np.maximum.at(last, r, step)
    lengths = last - first + 1
    offset = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    out = np.full(int(offset[-1]), np.nan)
    out[offset[r] + step - first[r]] = err
    return ErrorSeries(
        vehicle_ids=np.asarray(vehicle_ids, dtype=object)[codes].astype(str).astype(object),
        kind=np.asarray(vehicle_kind)[codes].astype(np.int8),
        switch_step=np.asarray(switch_step, dtype=np.int64)[codes],
        start_step=first.astype(np.int64), offset=offset, errors=out,
    )


def point_errors_m(pred: np.ndarray, future: np.ndarray, future_valid: np.ndarray, horizon_points: int = 1
                   ) -> tuple[np.ndarray, np.ndarray]:
    """‖Z − μ‖ at future point h: pred [B, >=h, 5], future [B, >=h, 2] (target frame)."""
    i = int(horizon_points) - 1
    d = np.asarray(pred[:, i, :2], dtype=np.float64) - np.asarray(future[:, i], dtype=np.float64)
    return np.hypot(d[:, 0], d[:, 1]), np.asarray(future_valid[:, i], dtype=bool)


# ------------------------------------------------------------------------------------ vehicle sets


@dataclass(frozen=True)
class VehicleSets:
    test_abnormal: list[str]
    test_normal: list[str]
    calib_normal: list[str]  # normal vehicles of the validation split (f)
    calib_abnormal: list[str]  # abnormal vehicles of the training split (g)
    available: dict[str, int]  # how many qualified before drawing
    # the split's size, so that a short test set can be told apart from a short run
    n_test_split: int = 0  # HVs in the test split (30 % of them)
    n_hvs: int = 0  # HVs of the run (CAVs are never targets)

    def all(self) -> list[str]:
        return sorted(set(self.test_abnormal) | set(self.test_normal) | set(self.calib_normal)
                      | set(self.calib_abnormal))

    def test(self) -> list[str]:
        return sorted(self.test_abnormal) + sorted(self.test_normal)


def vehicle_kinds(run) -> np.ndarray:
    """Per vehicle code: its kind on disk (0 normal, 1 abnormal, 2 CAV; -1 without rows)."""
    kind = np.full(len(run.vehicle_ids), -1, dtype=np.int64)
    kind[run.vid_code] = run.kind
    return kind


def _draw(ids: np.ndarray, n: int | None, seed: int, salt: int) -> list[str]:
    ids = np.sort(np.asarray(ids).astype(str))
    if n is not None and len(ids) > n:
        rng = np.random.default_rng([seed, salt])
        ids = np.sort(ids[rng.permutation(len(ids))[:n]])
    return ids.tolist()


def detection_vehicle_sets(run, seed: int = 0, n_each: int = N_TEST_EACH,
                           n_calib_abnormal: int | None = N_CALIB_ABNORMAL) -> VehicleSets:
    """The test and calibration vehicles of a run (module docstring). Deterministic by seed."""
    from models.dataset import CAV_KIND, run_split, switch_steps

    split = run_split(run, seed=0)  # PROTOCOL: split by id, seed 0
    ids = np.asarray(run.vehicle_ids).astype(str)
    kind = vehicle_kinds(run)
    sw = switch_steps(run)
    n_rows = np.bincount(run.vid_code, minlength=len(ids))
    abnormal = (kind == 1) & (sw >= 0)
    normal = (kind == 0) & (n_rows >= MIN_NORMAL_SAMPLES)
    assert not np.any((kind == CAV_KIND) & (abnormal | normal))
    in_test = np.isin(ids, split.test)
    in_val = np.isin(ids, split.val)
    in_train = np.isin(ids, split.train)
    groups = {
        "test_abnormal": ids[abnormal & in_test], "test_normal": ids[normal & in_test],
        "calib_normal": ids[normal & in_val], "calib_abnormal": ids[abnormal & in_train],
    }
    return VehicleSets(
        test_abnormal=_draw(groups["test_abnormal"], n_each, seed, 1),
        test_normal=_draw(groups["test_normal"], n_each, seed, 2),
        calib_normal=_draw(groups["calib_normal"], None, seed, 3),
        calib_abnormal=_draw(groups["calib_abnormal"], n_calib_abnormal, seed, 4),
        available={k: int(len(v)) for k, v in groups.items()},
        n_test_split=int(len(split.test)),
        n_hvs=int(len(split.train) + len(split.val) + len(split.test)),
    )


# -------------------------------------------------------------------------------------- predictors


def predictor_artifact(scenario: str, predictor: str) -> Path | None:
    """The graph `models.runtime` loads for the detector (h = 1): `<scenario>-<predictor>.h1.onnx`."""
    if predictor == "cv":
        return None
    return artifacts_dir() / f"{scenario}-{predictor}.h1.onnx"


def predictor_available(scenario: str, predictor: str) -> bool:
    path = predictor_artifact(scenario, predictor)
    return path is None or path.is_file()


def run_lane_width_m(run) -> float:
    """The lane width of the run's roads, which the neighbour rule uses (PROTOCOL §2)."""
    return float(run.meta["lane_width_m"])  # required and checked by read_run


def trained_lane_width_m(scenario: str, predictor: str) -> float | None:
    """`models.runtime.trained_lane_width_m` of the predictor in the folder it is loaded from."""
    from models.runtime import trained_lane_width_m as of_card

    return of_card(scenario, predictor, artifacts_dir())


def lane_width_note(run_width_m: float, trained_width_m: float | None, scenario: str,
                    predictor: str) -> str | None:
    """A line when the run's lanes are not as wide as the predictor's training lanes (pure): the
    neighbour rule follows the run's roads (right for them), but the model has not seen that geometry,
    and its errors, so the detector's figures, differ from those on its training roads."""
    from models.runtime import LANE_WIDTH_TOLERANCE_M

    if trained_width_m is None or abs(run_width_m - trained_width_m) <= LANE_WIDTH_TOLERANCE_M:
        return None
    return (f"run lane width {_metres(run_width_m)} m; {scenario}-{predictor} was trained on "
            f"{_metres(trained_width_m)} m lanes: its neighbour slots are chosen on the run's roads")


def run_lane_width_note(run, scenario: str, predictor: str) -> str | None:
    """`lane_width_note` of a run against the shipped predictor it is evaluated or calibrated with."""
    trained_m = trained_lane_width_m(scenario, predictor)
    return lane_width_note(run_lane_width_m(run), trained_m, scenario, predictor)


def _metres(value_m: float) -> str:
    """3.0 as "3.0", 3.25 as "3.25": a width of "3" reads as a count."""
    text = f"{value_m:g}"
    return text if "." in text else f"{value_m:.1f}"


def predictor_fingerprint(scenario: str, predictor: str) -> str:
    """sha256 (16 hex) of what a predictor computes with: both ONNX files that exist, or, for the
    constant-velocity baseline (code, no weights), its predictions on fixed inputs. The source of
    `models/cv.py` was hashed before: an edit that computed the same (an import) made the shipped
    calibrations look stale and their cached errors be recomputed."""
    digest = hashlib.sha256()
    if predictor == "cv":
        digest.update(_cv_predictions().tobytes())
        return digest.hexdigest()[:16]
    folder = artifacts_dir()  # the folder the predictor is loaded from (`models.runtime`)
    for ext in (".h1.onnx", ".onnx"):
        path = folder / f"{scenario}-{predictor}{ext}"
        if path.is_file():
            digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


def _cv_predictions() -> np.ndarray:
    """The constant-velocity predictor's 25 points for 64 fixed random tracks (accelerating, noisy,
    standing ones too), rounded to 1e-9 m so that the last bits of another CPU's arithmetic do not
    change the fingerprint."""
    from models.cv import ConstantVelocity
    from services.windows import HIST_POINTS, N_MAX

    rng = np.random.default_rng(20261225)
    steps = rng.normal(0.0, 1.0, (64, HIST_POINTS, 2)) * [0.2, 2.0] + [0.0, 3.0] * rng.random((64, 1, 1))
    target_hist = np.cumsum(steps, axis=1)
    target_hist -= target_hist[:, -1:, :]  # the target frame: (0, 0) at t0
    pred = ConstantVelocity().predict(target_hist.astype(np.float32), np.zeros((64, N_MAX, HIST_POINTS, 2),
                                      np.float32), np.zeros((64, N_MAX), np.float32))
    return np.round(np.asarray(pred, dtype=np.float64), 9)


def load_h_predictor(scenario: str, predictor: str, horizon_points: int = 1):
    """The predictor decoding the first h points (h = 1: the detector's), from `models.runtime`."""
    from models.runtime import load_predictor

    return load_predictor(scenario, predictor, horizon_points=horizon_points)


# ------------------------------------------------------------------------------------------ compute


def _run_stamp(run) -> dict:
    traj = Path(run.path) / "trajectories.parquet"
    st = traj.stat()
    return {"path": str(Path(run.path).resolve()), "size": st.st_size, "mtime_ns": st.st_mtime_ns,
            "seed": run.meta.get("seed"), "scenario": run.meta.get("scenario"),
            "n_rows": run.meta.get("n_rows")}


def cache_key(run, scenario: str, predictor: str, noise_level: int, vehicles: list[str],
              horizon_points: int = 1) -> str:
    from models.dataset import DATASET_VERSION

    blob = json.dumps({
        "version": ERRORS_VERSION, "dataset_version": DATASET_VERSION, "run": _run_stamp(run),
        "scenario": scenario, "predictor": predictor,
        "model": predictor_fingerprint(scenario, predictor), "noise_level": int(noise_level),
        "share": SHARING[predictor], "perception_seed": PERCEPTION_SEED,
        "horizon_points": int(horizon_points),
        "vehicles": hashlib.sha256("\n".join(sorted(vehicles)).encode()).hexdigest(),
    }, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


def error_series(
    run,
    scenario: str,
    predictors: list[str],
    noise_level: int,
    vehicles: list[str],
    *,
    cache_dir: Path | None = None,
    use_cache: bool = True,
    progress: bool = True,
    horizon_points: int = 1,
) -> dict[str, ErrorSeries]:
    """Error series of `vehicles` under each predictor (trained on `scenario`), cached per predictor.

    `cache_dir` defaults to `ERRORS_CACHE` (looked up at call time); `use_cache=False` neither reads
    nor writes a cache. `horizon_points` h > 1 (a sensitivity study; the service uses h = 1) scores
    point h of the prediction made at n - 2 h.

    Windows of one sharing setting are built once per chunk and fed to every predictor that uses it.
    """
    from models.dataset import CHUNK_WINDOWS, iter_run_windows, switch_steps, tracks_of_run, window_starts

    unknown = [p for p in predictors if p not in SHARING]
    if unknown:
        raise ValueError(f"unknown predictor(s) {unknown}; known: {sorted(SHARING)}")
    out: dict[str, ErrorSeries] = {}
    todo: list[str] = []
    paths: dict[str, Path | None] = {}
    for p in predictors:
        key = cache_key(run, scenario, p, noise_level, vehicles, horizon_points)
        path = Path(ERRORS_CACHE if cache_dir is None else cache_dir) / f"{key}.npz" if use_cache else None
        paths[p] = path
        if path is not None and path.is_file():
            out[p] = ErrorSeries.load(path)
        else:
            todo.append(p)
    if not todo:
        return out

    ids = np.asarray(run.vehicle_ids).astype(str)
    kind = vehicle_kinds(run)
    sw = switch_steps(run)
    targets = np.flatnonzero(np.isin(ids, np.asarray(vehicles, dtype=str)))
    lane_width_m = run_lane_width_m(run)
    # The fleet's fused view (with sharing) gives Z for every predictor, and the inputs of the
    # sharing ones; the no-sharing inputs come from each target's ego CAV (models.dataset).
    tracks = tracks_of_run(run, noise_level, True, PERCEPTION_SEED)
    vehicle, t0 = window_starts(tracks, targets, stride=1, need_future=False)
    for share in (True, False):
        group = [p for p in todo if SHARING[p] == share]
        if not group:
            continue
        models = {p: load_h_predictor(scenario, p, horizon_points) for p in group}
        errs = {p: np.full(len(t0), np.nan) for p in group}
        valid = np.zeros(len(t0), dtype=bool)
        chunks = iter_run_windows(run, tracks, vehicle, t0, share=share, noise_level=noise_level,
                                  perception_seed=PERCEPTION_SEED, lane_width_m=lane_width_m,
                                  chunk=CHUNK_WINDOWS)
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=len(t0), unit="win", mininterval=1.0,
                       desc=f"errors {scenario} noise {noise_level} {'+'.join(group)}")
        for rows, arrays in chunks:
            rows = np.asarray(rows)
            for p, model in models.items():
                pred = model.predict(arrays["target_hist"], arrays["nbr_hist"], arrays["nbr_mask"])
                e, ok = point_errors_m(pred, arrays["future"], arrays["future_valid"], horizon_points)
                errs[p][rows] = e
                valid[rows] = ok
            if bar is not None:
                bar.update(int(rows.max(initial=-1)) + 1 - bar.n if len(rows) else 0)
        if bar is not None:
            bar.close()
        for p in group:
            series = series_from_windows(vehicle, t0, errs[p], valid, ids, kind, sw, horizon_points)
            if paths[p] is not None:
                series.save(paths[p])
            out[p] = series
    return {p: out[p] for p in predictors}
