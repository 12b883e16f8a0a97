"""Detection scoring (PROTOCOL §4) on hand-built alarms."""

from __future__ import annotations

import numpy as np
import pytest

from services.metrics import DETECTION_KEYS, first_alarm_steps, score_detection

TRUTH = {"a1": 100, "a2": 100, "a3": 50, "a4": 80, "n1": None, "n2": None, "n3": None}


def test_score_follows_protocol() -> None:
    alarms = [
        ("a1", 112), ("a1", 130),  # detected, delay 12 (the second alarm is ignored)
        ("a2", 100),  # detected at the switch itself, delay 0
        ("a3", 20), ("a3", 60),  # first alarm before the switch: a false alarm, not detected
        # a4: never alarms -> missed
        ("n1", 5), ("n1", 300), ("n1", 700),  # one normal vehicle, three alarms: one false alarm
        ("x9", 10),  # not a scored vehicle
    ]
    r = score_detection(alarms, TRUTH, alpha=1e-3, threshold=6.9)
    assert tuple(r) == DETECTION_KEYS
    assert r["n_abnormal"] == 4 and r["n_normal"] == 3
    assert r["detected"] == 2
    assert r["fa_abnormal"] == 1 and r["fa_normal"] == 1 and r["false_alarms"] == 2
    assert r["add_samples"] == pytest.approx(6.0)
    assert r["detection_rate"] == pytest.approx(0.5)
    assert r["alpha"] == 1e-3 and r["threshold"] == 6.9


def test_alarm_order_does_not_matter_and_arrays_are_accepted() -> None:
    alarms = [("a1", 130), ("n2", 4), ("a1", 112)]
    vids = np.array([a[0] for a in alarms])
    steps = np.array([a[1] for a in alarms])
    assert score_detection(alarms, TRUTH, alpha=0.1, threshold=2.3) == score_detection(
        (vids, steps), TRUTH, alpha=0.1, threshold=2.3)
    assert first_alarm_steps(vids, steps) == {"a1": 112, "n2": 4}


def test_no_alarms_and_no_detections() -> None:
    r = score_detection([], TRUTH, alpha=0.01, threshold=4.6)
    assert r["detected"] == 0 and r["false_alarms"] == 0
    assert r["add_samples"] is None and r["detection_rate"] == 0.0
    r = score_detection([], {"n1": None}, alpha=0.01, threshold=4.6)
    assert r["detection_rate"] is None


def test_mismatched_arrays_are_rejected() -> None:
    with pytest.raises(ValueError, match="length"):
        first_alarm_steps(["a"], [1, 2])
