"""Prediction metrics (PROTOCOL §3) on known values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.metrics import prediction_errors_m, prediction_metrics


def test_errors_are_euclidean_and_ignore_sigma() -> None:
    pred = np.zeros((1, 2, 5))
    pred[..., 2:4] = 99.0
    future = np.array([[[3.0, 4.0], [0.0, -2.0]]])
    np.testing.assert_allclose(prediction_errors_m(pred, future), [[5.0, 2.0]])
    np.testing.assert_allclose(prediction_errors_m(pred[..., :2], future), [[5.0, 2.0]])


def test_known_values() -> None:
    # sample 0: error grows as 0.1·k m at point k (along x); sample 1: constant 1 m error (along y)
    k = np.arange(1, 26)
    future = np.zeros((2, 25, 2))
    pred = np.zeros((2, 25, 5))
    pred[0, :, 0] = 0.1 * k
    pred[1, :, 1] = -1.0
    m = prediction_metrics(pred, future)
    expected_rmse = [math.sqrt(((0.1 * p) ** 2 + 1.0) / 2) for p in (5, 10, 15, 20, 25)]
    np.testing.assert_allclose(m["rmse_m"], expected_rmse)
    assert m["ade_m"] == pytest.approx((0.1 * k.mean() + 1.0) / 2)
    assert m["fde_m"] == pytest.approx((2.5 + 1.0) / 2)
    assert m["n_samples"] == 2


def test_mask_drops_invalid_points_and_samples() -> None:
    future = np.zeros((3, 25, 2))
    pred = np.zeros((3, 25, 5))
    pred[0, :, 0] = 1.0
    pred[1, :, 0] = 3.0
    pred[2, :, 0] = 1000.0  # never valid: must not count
    valid = np.ones((3, 25), dtype=bool)
    valid[1, 20:] = False  # sample 1 lacks points 21..25 (FDE and RMSE at 5 s)
    valid[2] = False
    m = prediction_metrics(pred, future, valid)
    assert m["n_samples"] == 2
    np.testing.assert_allclose(m["rmse_m"][:4], [math.sqrt(5.0)] * 4)
    assert m["rmse_m"][4] == pytest.approx(1.0)
    assert m["fde_m"] == pytest.approx(1.0)
    assert m["ade_m"] == pytest.approx((25 * 1.0 + 20 * 3.0) / 45)


def test_no_valid_point_gives_nan_and_bad_shapes_raise() -> None:
    m = prediction_metrics(np.zeros((1, 25, 5)), np.zeros((1, 25, 2)), np.zeros((1, 25), dtype=bool))
    assert m["n_samples"] == 0 and math.isnan(m["ade_m"]) and all(math.isnan(r) for r in m["rmse_m"])
    with pytest.raises(ValueError, match="future"):
        prediction_metrics(np.zeros((1, 25, 5)), np.zeros((1, 24, 2)))
    with pytest.raises(ValueError, match="25 future points"):
        prediction_metrics(np.zeros((1, 10, 5)), np.zeros((1, 10, 2)))


def test_non_finite_predictions_are_left_out_not_propagated() -> None:
    """A predictor that emits NaN for one sample must not turn every figure into NaN."""
    future = np.zeros((3, 25, 2))
    pred = np.zeros((3, 25, 5))
    pred[0, :, 0] = 1.0
    pred[1, :, 0] = 3.0
    pred[2, :, 0] = np.nan  # one whole sample is NaN
    pred[1, 24, 1] = np.inf  # and one point of another
    m = prediction_metrics(pred, future)
    assert m["n_samples"] == 2
    assert m["ade_m"] == pytest.approx((25 * 1.0 + 24 * 3.0) / 49)
    assert m["fde_m"] == pytest.approx(1.0)
    np.testing.assert_allclose(m["rmse_m"][:4], [math.sqrt(5.0)] * 4)
    assert m["rmse_m"][4] == pytest.approx(1.0)
