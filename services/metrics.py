"""Metrics, exactly as PROTOCOL.md defines them. Pure numpy, no I/O.

Two parts: prediction metrics (PROTOCOL §3) first, detection metrics (PROTOCOL §4) after.
"""

from __future__ import annotations

import numpy as np

from services.windows import FUTURE_POINTS

# ---------------------------------------------------------------------------------------------
# Prediction metrics (PROTOCOL §3): RMSE at 1..5 s, ADE, FDE, in metres, on a future-valid mask
# ---------------------------------------------------------------------------------------------

RMSE_POINTS = (5, 10, 15, 20, 25)  # 1-based future points at 1, 2, 3, 4, 5 s


def prediction_errors_m(pred: np.ndarray, future: np.ndarray) -> np.ndarray:
    """Euclidean error [B, T] between predicted means and the observed future [B, T, 2].

    `pred` is either [B, T, 5] (μx, μy, σx, σy, ρ) or [B, T, 2] means; only μ is used.
    """
    pred = np.asarray(pred, dtype=np.float64)
    future = np.asarray(future, dtype=np.float64)
    if pred.ndim != 3 or pred.shape[-1] not in (2, 5):
        raise ValueError(f"pred must have shape [B, T, 5] or [B, T, 2], got {pred.shape}")
    if future.shape != pred.shape[:2] + (2,):
        raise ValueError(f"future must have shape {pred.shape[:2] + (2,)}, got {future.shape}")
    d = pred[..., :2] - future
    return np.hypot(d[..., 0], d[..., 1])


def prediction_metrics(
    pred: np.ndarray, future: np.ndarray, future_valid: np.ndarray | None = None
) -> dict[str, object]:
    """RMSE at 1..5 s, ADE and FDE of B predictions of the 25 future points.

    - `rmse_m[i]`: root of the mean squared Euclidean error at future point 5·(i+1), over the
      samples whose point is valid.
    - `ade_m`: mean Euclidean error over every valid (sample, point) of the 25 points.
    - `fde_m`: mean Euclidean error at point 25 over the samples valid there.
    - `n_samples`: samples with at least one valid future point.
    A figure with no valid point is NaN (written as null in JSON).
    """
    err = prediction_errors_m(pred, future)
    if err.shape[1] != FUTURE_POINTS:
        raise ValueError(f"pred must cover {FUTURE_POINTS} future points, got {err.shape[1]}")
    valid = np.ones(err.shape, dtype=bool) if future_valid is None else np.asarray(future_valid, dtype=bool)
    if valid.shape != err.shape:
        raise ValueError(f"future_valid must have shape {err.shape}, got {valid.shape}")
    valid = valid & np.isfinite(err)
    rmse = []
    for point in RMSE_POINTS:
        ok = valid[:, point - 1]
        rmse.append(float(np.sqrt(np.mean(err[ok, point - 1] ** 2))) if ok.any() else float("nan"))
    ade = float(err[valid].mean()) if valid.any() else float("nan")
    last = valid[:, -1]
    fde = float(err[last, -1].mean()) if last.any() else float("nan")
    return {"rmse_m": rmse, "ade_m": ade, "fde_m": fde, "n_samples": int(valid.any(axis=1).sum())}


# ---------------------------------------------------------------------------------------------
# Detection metrics (PROTOCOL §4)
# ---------------------------------------------------------------------------------------------

DETECTION_KEYS = ("n_abnormal", "n_normal", "detected", "fa_abnormal", "fa_normal", "false_alarms",
                  "add_samples", "detection_rate", "alpha", "threshold")


def first_alarm_steps(
    alarm_vids: np.ndarray | list, alarm_steps: np.ndarray | list
) -> dict[str, int]:
    """The earliest alarm step of each vehicle among (vehicle id, step) alarm pairs."""
    vids = np.asarray(alarm_vids, dtype=object).reshape(-1)
    steps = np.asarray(alarm_steps, dtype=np.int64).reshape(-1)
    if vids.shape != steps.shape:
        raise ValueError(f"alarm vids and steps differ in length: {vids.shape[0]} vs {steps.shape[0]}")
    first: dict[str, int] = {}
    for vid, step in zip(vids.tolist(), steps.tolist(), strict=True):
        key = str(vid)
        if key not in first or step < first[key]:
            first[key] = int(step)
    return first


def score_detection(
    alarms: list[tuple[str, int]] | tuple[np.ndarray, np.ndarray],
    switch_steps: dict[str, int | None],
    *,
    alpha: float,
    threshold: float,
) -> dict[str, object]:
    """Detection figures of PROTOCOL §4 from alarms and the ground truth of the scored vehicles.

    - `alarms`: (vehicle id, 10 Hz step) pairs, as a list of tuples or as (vids, steps) arrays;
      several per vehicle are fine (the detector resets and keeps monitoring). Alarms on vehicles
      not in `switch_steps` are ignored (they are not in the test set).
    - `switch_steps`: every scored vehicle -> its switch step if abnormal, None if normal.

    Each vehicle is judged by its FIRST alarm, the detector's stopping time (paper Algorithm 1
    stops there), so each vehicle counts at most once and the false-alarm counts are numbers of
    vehicles (<= 300 each, as in the paper's tables):
    - abnormal, first alarm at or after the switch: detected, delay = first alarm - switch;
    - abnormal, first alarm before the switch: a false alarm (`fa_abnormal`), not detected;
    - normal with any alarm: a false alarm (`fa_normal`);
    - `add_samples`: mean delay over detected vehicles (None when none is detected);
    - `detection_rate`: detected / abnormal vehicles (None when there are none).
    """
    if isinstance(alarms, tuple) and len(alarms) == 2 and not isinstance(alarms[0], str):
        first = first_alarm_steps(alarms[0], alarms[1])
    else:
        pairs = list(alarms)
        first = first_alarm_steps([p[0] for p in pairs], [p[1] for p in pairs])
    n_abnormal = n_normal = detected = fa_abnormal = fa_normal = 0
    delays: list[int] = []
    for vid, switch in switch_steps.items():
        alarm = first.get(str(vid))
        if switch is None:
            n_normal += 1
            fa_normal += alarm is not None
            continue
        n_abnormal += 1
        if alarm is None:
            continue
        if alarm >= switch:
            detected += 1
            delays.append(alarm - int(switch))
        else:
            fa_abnormal += 1
    return {
        "n_abnormal": n_abnormal,
        "n_normal": n_normal,
        "detected": detected,
        "fa_abnormal": fa_abnormal,
        "fa_normal": fa_normal,
        "false_alarms": fa_abnormal + fa_normal,
        "add_samples": float(np.mean(delays)) if delays else None,
        "detection_rate": detected / n_abnormal if n_abnormal else None,
        "alpha": float(alpha),
        "threshold": float(threshold),
    }
