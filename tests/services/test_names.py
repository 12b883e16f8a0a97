"""One list per concept: the scenarios, predictors, detectors and noise levels are `services.cli`'s.

The places that must spell a list again (a pydantic Literal takes literal values; a mapping keyed
by it) are checked against the one tuple here, so that they cannot drift from it.
"""

from __future__ import annotations

from typing import get_args

import pytest
from pydantic import ValidationError

from loadtest.perception import NOISE_LEVELS_M
from services.cli import DETECTORS, LEARNT_PREDICTORS, NOISE_LEVELS, PREDICTORS, SCENARIOS
from services.errors import SHARING
from services.settings import Settings


def test_the_settings_literals_are_the_cli_lists() -> None:
    fields = Settings.model_fields
    assert get_args(fields["scenario"].annotation) == SCENARIOS
    assert get_args(fields["predictor"].annotation) == PREDICTORS
    assert get_args(fields["detector"].annotation) == DETECTORS


def test_the_settings_noise_levels_are_the_cli_levels() -> None:
    for level in NOISE_LEVELS:
        assert Settings(noise_level=level).noise_level == level
    for level in (min(NOISE_LEVELS) - 1, max(NOISE_LEVELS) + 1):
        with pytest.raises(ValidationError):
            Settings(noise_level=level)


def test_every_list_agrees_with_the_definitions_it_names() -> None:
    assert NOISE_LEVELS == tuple(sorted(NOISE_LEVELS_M))  # the levels perception defines
    assert set(SHARING) == set(PREDICTORS)  # the error series knows every predictor's inputs
    assert set(LEARNT_PREDICTORS) == set(PREDICTORS) - {"cv"}


def test_every_reader_of_the_artifacts_follows_one_variable(tmp_path, monkeypatch) -> None:
    """What is loaded, fingerprinted, calibrated and checked is one folder: HVWATCH_ARTIFACTS_DIR
    (models.runtime followed it while the error cache's fingerprint, eval-predict's check, the
    calibration files and the demo read the repository's folder)."""
    from loadtest.demo import shipped_predictor
    from models.runtime import models_dir
    from services.calibrate import detector_path
    from services.errors import predictor_artifact

    monkeypatch.setenv("HVWATCH_ARTIFACTS_DIR", str(tmp_path))
    assert models_dir() == tmp_path
    assert predictor_artifact("highway", "meatp").parent == tmp_path
    assert detector_path("highway", "meatp").parent == tmp_path
    (tmp_path / "urban-cv.detector.json").write_text("{}")
    assert shipped_predictor("urban") == "cv"  # found there: no MEATP graph in that folder
