"""Metrics, exactly as PROTOCOL.md defines them. Pure numpy, no I/O.

Two parts: prediction metrics (PROTOCOL §3) first, detection metrics (PROTOCOL §4) after.
"""

from __future__ import annotations

import numpy as np

# ---------------------------------------------------------------------------------------------
# Prediction metrics (PROTOCOL §3): RMSE at 1..5 s, ADE, FDE, in metres, on a future-valid mask
# ---------------------------------------------------------------------------------------------

FUTURE_POINTS = 25  # 5 s at 5 Hz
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
