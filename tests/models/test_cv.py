"""Constant-velocity predictor: exact on constant-velocity tracks, documented σ, shapes."""

from __future__ import annotations

import numpy as np
import pytest

from models.cv import ConstantVelocity, cv_velocity_mps, fit_sigma
from services.metrics import prediction_metrics


def cv_history(v_xy: np.ndarray) -> np.ndarray:
    t = (np.arange(16) - 15) * 0.2
    return (v_xy[:, None, :] * t[None, :, None]).astype(np.float32)


def test_exact_on_constant_velocity_tracks() -> None:
    v = np.array([[0.0, 25.0], [0.5, 12.0], [-1.0, 0.0]])
    hist = cv_history(v)
    cv = ConstantVelocity()
    pred = cv.predict(hist, np.zeros((3, 8, 16, 2), np.float32), np.zeros((3, 8), np.float32))
    assert pred.shape == (3, 25, 5) and pred.dtype == np.float32
    t = np.arange(1, 26) * 0.2
    np.testing.assert_allclose(pred[..., :2], v[:, None, :] * t[None, :, None], atol=1e-4)
    m = prediction_metrics(pred, v[:, None, :] * t[None, :, None])
    assert max(m["rmse_m"]) < 1e-4 and m["fde_m"] < 1e-4
    np.testing.assert_allclose(cv_velocity_mps(hist), v, atol=1e-4)


def test_velocity_uses_only_the_last_points() -> None:
    hist = cv_history(np.array([[0.0, 10.0]]))
    hist[:, :8, 1] -= 50.0  # a jump long ago must not matter
    np.testing.assert_allclose(cv_velocity_mps(hist), [[0.0, 10.0]], atol=1e-4)


def test_sigma_rule_and_rho() -> None:
    pred = ConstantVelocity(horizon_points=3).predict(np.zeros((2, 16, 2)))
    assert pred.shape == (2, 3, 5)
    np.testing.assert_allclose(pred[0, :, 2], [0.12, 0.14, 0.16], atol=1e-6)
    np.testing.assert_allclose(pred[0, :, 3], [0.18, 0.26, 0.34], atol=1e-6)
    np.testing.assert_array_equal(pred[..., 4], 0.0)


def test_fitted_sigma_is_the_rms_error_per_point() -> None:
    pred = np.zeros((2, 25, 5))
    future = np.zeros((2, 25, 2))
    future[0, :, 0] = 3.0
    future[1, :, 0] = -4.0
    future[:, :, 1] = 1.0
    valid = np.ones((2, 25), dtype=bool)
    sigma = fit_sigma(pred, future, valid)
    np.testing.assert_allclose(sigma[:, 0], np.sqrt(12.5))
    np.testing.assert_allclose(sigma[:, 1], 1.0)
    out = ConstantVelocity(sigma_xy_m=sigma).predict(np.zeros((1, 16, 2)))
    np.testing.assert_allclose(out[0, :, 2], np.sqrt(12.5), rtol=1e-6)
    with pytest.raises(ValueError, match="sigma_xy_m"):
        ConstantVelocity(sigma_xy_m=np.zeros((25, 2)))
