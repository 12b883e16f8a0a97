"""Calibration: Gaussian fits, MCuSum candidates, GLRT minimum changes, the detector JSON."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from services.calibrate import (
    GLRT_FRACTION,
    MCUSUM_NOISE_MAX,
    NU_M_FLOOR_M,
    SCHEMA,
    DetectorFileError,
    calibrate,
    fit_gaussian,
    level_section,
    load_detector,
    load_detector_doc,
    mcusum_candidates,
)
from services.detectors import CuSum, MCuSum, build_detector


def test_fit_gaussian_ignores_missing_errors() -> None:
    x = np.array([1.0, 2.0, 3.0, np.nan])
    f = fit_gaussian(x)
    assert f == {"mu": 2.0, "sigma": pytest.approx(1.0), "n_samples": 3}
    with pytest.raises(ValueError, match="at least 2"):
        fit_gaussian(np.array([1.0, np.nan]))
    assert fit_gaussian(np.array([0.5, 0.5]))["sigma"] > 0  # floored, never 0


@pytest.mark.parametrize("level", [0, 1, 2, 3, 4])
def test_mcusum_candidates_are_four_small_seeded_perturbations(level: int) -> None:
    mu1, s1 = 1.2, 0.9
    c = mcusum_candidates(mu1, s1, level)
    assert c == mcusum_candidates(mu1, s1, level)  # reproducible
    assert len(c) == 4 and len({tuple(x) for x in c}) == 4
    mus = sorted({x[0] for x in c})
    sigmas = sorted({x[1] for x in c})
    assert len(mus) == 2 and len(sigmas) == 2  # two perturbations of each, every combination
    assert all(abs(m - mu1) < MCUSUM_NOISE_MAX for m in mus)
    assert all(abs(s - s1) < MCUSUM_NOISE_MAX for s in sigmas)
    assert mcusum_candidates(mu1, s1, level) != mcusum_candidates(mu1, s1, (level + 1) % 5)


def test_mcusum_candidates_stay_valid_and_distinct_for_small_mu1_and_sigma1() -> None:
    # the shipped fits are of this size (mu1, sigma1 of a few centimetres to decimetres): clamped
    # perturbations made two of the four candidates equal at noise 1 (M = 3 under b = log(4 / alpha))
    for mu1, s1 in ((0.1, 0.05), (0.284, 0.183), (0.02, 0.01)):
        for level in range(5):
            c = mcusum_candidates(mu1, s1, level)
            assert len({tuple(x) for x in c}) == 4
            assert all(s >= 0.5 * s1 and m > 0 for m, s in c)


def test_level_section_feeds_every_detector() -> None:
    rng = np.random.default_rng(0)
    f_err = np.abs(rng.normal(0.3, 0.2, 5000))
    g_err = np.abs(rng.normal(1.0, 0.6, 3000))
    sec = level_section(f_err, g_err, 2, 40, 30)
    assert sec["f"]["n_samples"] == 5000 and sec["f"]["n_vehicles"] == 40
    assert sec["g"]["n_samples"] == 3000 and sec["g"]["n_vehicles"] == 30
    assert sec["cusum"]["mu0"] == pytest.approx(f_err.mean())
    assert sec["cusum"]["sigma1"] == pytest.approx(g_err.std(ddof=1))
    glrt = sec["glrt"]
    assert glrt["nu_m"] == pytest.approx(GLRT_FRACTION * (g_err.mean() - f_err.mean()))
    assert glrt["delta_m"] == pytest.approx(GLRT_FRACTION * (g_err.std(ddof=1) - f_err.std(ddof=1)))
    json.dumps(sec)  # plain JSON types only
    for kind in ("cusum", "mcusum", "glrt"):
        det = build_detector(kind, sec, 1e-3)
        state, _ = det.update(det.init(2), np.array([0.3, 2.0]))
        assert state["stat"][1] > state["stat"][0]  # a large error pushes toward g


def test_degenerate_fit_keeps_glrt_usable() -> None:
    sec = level_section(np.array([1.0, 1.2, 0.8]), np.array([0.5, 0.6, 0.4]), 0, 1, 1)
    assert sec["glrt"]["nu_m"] == NU_M_FLOOR_M and sec["glrt"]["delta_m"] == 0.0
    build_detector("glrt", sec, 0.01)


@pytest.mark.slow
def test_calibrate_a_short_run_end_to_end(short_highway_run, tmp_path: Path) -> None:
    """Real SUMO run, real perception and windows, the cv predictor: f, g and a usable JSON per level."""
    artifacts = tmp_path / "artifacts"
    docs = calibrate(short_highway_run, "highway", ["cv"], noise_levels=(0, 2), progress=False,
                     artifacts=artifacts, cache_dir=tmp_path / "cache")
    doc = load_detector_doc("highway", "cv", artifacts)
    assert doc == json.loads(json.dumps(docs["cv"]))
    assert doc["schema"] == SCHEMA and doc["predictor"] == "cv" and set(doc["noise_levels"]) == {"0", "2"}
    assert doc["data"]["run"] == str(short_highway_run.path)
    for level in ("0", "2"):
        sec = doc["noise_levels"][level]
        assert sec["f"]["n_samples"] > 100 and sec["g"]["n_samples"] > 100
        assert sec["f"]["sigma"] > 0 and sec["g"]["sigma"] > 0
    # observation noise makes the errors larger
    assert doc["noise_levels"]["2"]["f"]["mu"] > doc["noise_levels"]["0"]["f"]["mu"]
    assert isinstance(load_detector("highway", "cv", "cusum", 0, 1e-3, artifacts), CuSum)
    assert isinstance(load_detector("highway", "cv", "mcusum", 2, 1e-3, artifacts), MCuSum)
    with pytest.raises(ValueError, match="noise level 4"):
        load_detector("highway", "cv", "cusum", 4, 1e-3, artifacts)
    with pytest.raises(FileNotFoundError, match="hvwatch calibrate"):
        load_detector("urban", "cv", "cusum", 0, 1e-3, artifacts)


@pytest.mark.parametrize(
    "text",
    ['{"schema": ', "", "[1, 2]", json.dumps({"schema": SCHEMA}),
     json.dumps({"schema": SCHEMA, "noise_levels": {"0": {"cusum": {"mu0": 0.1}}}}),
     json.dumps({"schema": SCHEMA, "noise_levels": {"0": [1, 2]}})],
)
def test_a_damaged_detector_file_is_named(tmp_path: Path, text: str) -> None:
    """A truncated or malformed calibration was a traceback, or reported as a bad --noise."""
    path = tmp_path / "highway-cv.detector.json"
    path.write_text(text)
    with pytest.raises(DetectorFileError) as info:
        load_detector("highway", "cv", "cusum", 0, 1e-3, tmp_path)
    assert str(info.value).startswith(f"{path}: ")


def test_a_calibration_of_another_model_copied_under_this_name_is_refused(tmp_path: Path) -> None:
    """Before: urban-cv.detector.json copied in as highway-meatp.detector.json was served (its f and g
    fitted to another predictor's errors)."""
    from services.paths import ARTIFACTS_DIR

    path = tmp_path / "highway-meatp.detector.json"
    path.write_text((ARTIFACTS_DIR / "urban-cv.detector.json").read_text())
    with pytest.raises(DetectorFileError, match=f"{path}: the calibration of urban-cv, not of highway-meatp"):
        load_detector("highway", "meatp", "cusum", 0, 1e-3, tmp_path)
    (tmp_path / "urban-cv.detector.json").write_text(path.read_text())  # under its own name: served
    assert isinstance(load_detector("urban", "cv", "cusum", 0, 1e-3, tmp_path), CuSum)


def test_every_shipped_calibration_names_the_predictor_it_was_made_with() -> None:
    """A shipped detector file's `predictor_sha256` is the fingerprint of the predictor shipped beside
    it, else `eval-detect` says "recalibrate" and recomputes its errors. The constant-velocity
    baseline's fingerprint is of its predictions, not its source: an edit of models/cv.py that
    computes the same (session 16's import) made the shipped cv calibrations look stale."""
    import json

    from services.errors import predictor_fingerprint
    from services.paths import ARTIFACTS_DIR

    shipped = sorted(ARTIFACTS_DIR.glob("*.detector.json"))
    assert len(shipped) == 8
    for path in shipped:
        doc = json.loads(path.read_text())
        scenario, predictor = path.name.removesuffix(".detector.json").split("-", 1)
        assert doc["data"]["predictor_sha256"] == predictor_fingerprint(scenario, predictor), path.name


# ------------------------------------------------------------------------ the CLI: where it writes


@pytest.fixture(scope="module")
def shared_errors_cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One error cache for this module's CLI runs (never the repository's .cache/errors)."""
    return tmp_path_factory.mktemp("errors-cache")


@pytest.fixture()
def own_artifacts(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, shared_errors_cache: Path) -> Path:
    """HVWATCH_ARTIFACTS_DIR at a copy of the shipped highway-cv calibration: should a refusal regress,
    the copy is what gets replaced, not the git-tracked file."""
    import shutil

    import services.errors
    from services.paths import ARTIFACTS_DIR

    folder = tmp_path / "artifacts"
    folder.mkdir()
    shutil.copy(ARTIFACTS_DIR / "highway-cv.detector.json", folder)
    monkeypatch.setenv("HVWATCH_ARTIFACTS_DIR", str(folder))
    monkeypatch.setattr(services.errors, "ERRORS_CACHE", shared_errors_cache)
    return folder


def test_the_output_is_the_shipped_file_only_without_data(own_artifacts: Path) -> None:
    from services.calibrate import detector_path, output_path
    from services.cli import CliError

    assert output_path("highway", "cv", None, None) == detector_path("highway", "cv") == \
        own_artifacts / "highway-cv.detector.json"
    assert output_path("highway", "cv", None, "elsewhere.json") == Path("elsewhere.json")
    assert output_path("highway", "cv", "runs/grid30", "mine.json") == Path("mine.json")
    with pytest.raises(CliError, match=r"^--out: .*--data runs/grid30.*--out PATH"):
        output_path("highway", "cv", "runs/grid30", None)


@pytest.mark.slow
def test_calibrate_on_own_data_needs_out_and_never_replaces_the_shipped_file(
        short_highway_run, own_artifacts: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A reviewer's `hvwatch calibrate --scenario urban --predictor meatp --data runs/grid30` replaced
    the shipped, git-tracked urban-meatp.detector.json with a fit on their own network, silently."""
    from services.cli import main

    shipped = own_artifacts / "highway-cv.detector.json"
    before = shipped.read_bytes()
    argv = ["calibrate", "--scenario", "highway", "--predictor", "cv", "--data", str(short_highway_run.path)]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("hvwatch calibrate: error: --out: "), err
    assert shipped.read_bytes() == before

    mine = tmp_path / "mine" / "highway-cv.detector.json"
    assert main([*argv, "--out", str(mine)]) == 0
    assert f"wrote {mine}" in capsys.readouterr().out
    assert shipped.read_bytes() == before
    doc = json.loads(mine.read_text())
    assert doc["schema"] == SCHEMA and doc["data"]["run"] == short_highway_run.label
    assert set(doc["noise_levels"]) == {"0", "1", "2", "3", "4"}


@pytest.mark.slow
def test_calibrate_without_data_still_regenerates_the_shipped_file(
        short_highway_run, own_artifacts: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    """README's way of regenerating a shipped calibration, `hvwatch calibrate --scenario S --predictor P`
    (the standard run, no --data), writes the file the service loads, as before."""
    import services.calibrate
    from services.cli import main

    # the short run stands in for the standard one (60 simulated minutes)
    monkeypatch.setattr(services.calibrate, "resolve_run",
                        lambda scenario, data: short_highway_run if data is None else pytest.fail(data))
    shipped = own_artifacts / "highway-cv.detector.json"
    assert main(["calibrate", "--scenario", "highway", "--predictor", "cv"]) == 0
    assert f"wrote {shipped}" in capsys.readouterr().out
    assert json.loads(shipped.read_text())["data"]["run"] == short_highway_run.label
