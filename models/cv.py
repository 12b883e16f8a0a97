"""Constant-velocity predictor: the physics baseline, no training. numpy only (the service may use it).

Same interface as the learnt predictors: `predict(target_hist, nbr_hist, nbr_mask) -> pred [B, T, 5]`
in the target frame. Rules:

- Velocity: the least-squares slope of the last `VELOCITY_POINTS` history points (0.8 s at 5 Hz).
  One step (0.2 s) would amplify observation noise five-fold; a short fit keeps the estimate
  responsive while averaging the noise. Exact on a constant-velocity track.
- Mean: μ(t) = p(t0) + v·t for the future points t = 0.2, 0.4, ..., 5 s (p(t0) is (0, 0) in the
  target frame by construction, but the last history point is used so any frame works).
- σ: per future point and axis. Either fitted (`fit_sigma`: the RMS of CV's own error per point and
  axis on training windows), or by default the growth rule σ(t) = σ0 + rate·t with
  σx = 0.1 + 0.1·t m (lateral) and σy = 0.1 + 0.4·t m (longitudinal; speed changes dominate). ρ = 0.
"""

from __future__ import annotations

import numpy as np

from services.windows import FUTURE_POINTS, MODEL_STEP_S

VELOCITY_POINTS = 5
DEFAULT_SIGMA0_M = (0.1, 0.1)
DEFAULT_SIGMA_RATE_MPS = (0.1, 0.4)


def cv_velocity_mps(target_hist: np.ndarray, points: int = VELOCITY_POINTS) -> np.ndarray:
    """Velocity [B, 2] (m/s, target frame): least-squares slope over the last `points` history points."""
    hist = np.asarray(target_hist, dtype=np.float64)[:, -points:, :]
    t = (np.arange(hist.shape[1]) - (hist.shape[1] - 1)) * MODEL_STEP_S
    tc = t - t.mean()
    denom = float((tc**2).sum())
    if denom == 0.0:
        return np.zeros((hist.shape[0], 2))
    return np.einsum("t,btc->bc", tc, hist - hist.mean(axis=1, keepdims=True)) / denom


class ConstantVelocity:
    """Constant-velocity predictor over `horizon_points` future points (5 Hz)."""

    name = "cv"

    def __init__(self, horizon_points: int = FUTURE_POINTS, sigma_xy_m: np.ndarray | None = None) -> None:
        if horizon_points < 1:
            raise ValueError(f"horizon_points must be at least 1, got {horizon_points}")
        self.horizon_points = horizon_points
        t = np.arange(1, horizon_points + 1) * MODEL_STEP_S
        if sigma_xy_m is None:
            sigma = np.asarray(DEFAULT_SIGMA0_M) + np.asarray(DEFAULT_SIGMA_RATE_MPS) * t[:, None]
        else:
            sigma = np.asarray(sigma_xy_m, dtype=np.float64)
            bad_shape = sigma.ndim != 2 or sigma.shape[1] != 2 or sigma.shape[0] < horizon_points
            if bad_shape or (sigma <= 0).any():
                raise ValueError(
                    f"sigma_xy_m must be positive with shape [>= {horizon_points}, 2], got {sigma.shape}"
                )
            sigma = sigma[:horizon_points]
        self.sigma_xy_m = sigma
        self._t_s = t

    def predict(self, target_hist: np.ndarray, nbr_hist: np.ndarray | None = None,
                nbr_mask: np.ndarray | None = None) -> np.ndarray:
        """pred float32 [B, T, 5] = (μx, μy, σx, σy, ρ); neighbours are ignored by design."""
        target_hist = np.asarray(target_hist)
        if target_hist.ndim != 3 or target_hist.shape[-1] != 2 or target_hist.shape[1] < 2:
            raise ValueError(f"target_hist must have shape [B, >=2, 2], got {target_hist.shape}")
        v = cv_velocity_mps(target_hist)
        last = np.asarray(target_hist[:, -1, :], dtype=np.float64)
        mu = last[:, None, :] + v[:, None, :] * self._t_s[None, :, None]
        b = len(target_hist)
        sigma = np.broadcast_to(self.sigma_xy_m, (b, self.horizon_points, 2))
        out = np.concatenate([mu, sigma, np.zeros((b, self.horizon_points, 1))], axis=-1)
        return out.astype(np.float32)


def fit_sigma(
    pred: np.ndarray, future: np.ndarray, future_valid: np.ndarray, floor_m: float = 0.05
) -> np.ndarray:
    """Per-point, per-axis RMS error [T, 2] of predictions on training windows (σ of a fitted CV)."""
    err2 = (np.asarray(pred, dtype=np.float64)[..., :2] - np.asarray(future, dtype=np.float64)) ** 2
    valid = np.asarray(future_valid, dtype=bool)[..., None]
    n = valid.sum(axis=0)
    ms = np.divide((err2 * valid).sum(axis=0), n, out=np.full(err2.shape[1:], floor_m**2), where=n > 0)
    return np.maximum(np.sqrt(ms), floor_m)
