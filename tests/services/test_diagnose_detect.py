"""The pure cores of `hvwatch diagnose-detect` (the study itself runs on the standard runs)."""

from __future__ import annotations

import numpy as np

from services.diagnose_detect import (
    CLASSES,
    acceleration_class,
    ground_truth_series,
    polynomial_errors_m,
)


def _track(accel_mps2: float, n: int = 80) -> np.ndarray:
    t = np.arange(n) * 0.1
    return np.stack([0.3 * t, 20.0 * t + 0.5 * accel_mps2 * t**2], axis=-1)


def test_polynomial_extrapolation_is_exact_for_its_own_motion() -> None:
    cv = polynomial_errors_m(_track(0.0), degree=1, points=5)
    ca = polynomial_errors_m(_track(2.6), degree=2, points=4)
    lag = polynomial_errors_m(_track(2.6), degree=1, points=5)
    first = 32  # 3 s of history (31 samples) and the 0.2 s horizon
    assert np.isnan(cv[:first]).all() and np.isfinite(cv[first:]).all()
    np.testing.assert_allclose(cv[first:], 0.0, atol=1e-9)
    np.testing.assert_allclose(ca[first:], 0.0, atol=1e-9)
    # constant velocity lags an accelerating car: the line through 5 points 0.2 s apart, centred
    # 0.4 s back, misses x = a t^2 / 2 at +0.2 s by a (0.6^2 / 2 - mean((t - c)^2) / 2) = 0.14 a
    np.testing.assert_allclose(lag[first:], 0.14 * 2.6, atol=1e-9)
    assert np.isnan(polynomial_errors_m(_track(0.0, n=20), 1, 5)).all()


def test_acceleration_classes_take_the_first_that_applies() -> None:
    lo = np.array([-4.0, -2.0, -0.5, -0.5, -4.0])
    hi = np.array([0.0, 0.0, 2.0, 0.5, 3.0])
    got = [CLASSES[i] for i in acceleration_class(lo, hi)]
    assert got == ["hard braking", "braking", "accelerating", "none", "hard braking"]


def test_ground_truth_series_layout() -> None:
    tracks = {"a": (np.arange(100, 180), _track(0.0)), "b": (np.arange(5, 65), _track(1.0, 60))}
    series = ground_truth_series(["b", "a"], tracks, {"a": 0, "b": 1}, {"a": -1, "b": 40}, 1, 5)
    assert series.vehicle_ids.tolist() == ["b", "a"]
    assert series.start_step.tolist() == [5, 100] and series.lengths.tolist() == [60, 80]
    assert series.kind.tolist() == [1, 0] and series.switch_step.tolist() == [40, -1]
    np.testing.assert_allclose(series.errors_of(1)[32:], 0.0, atol=1e-9)
