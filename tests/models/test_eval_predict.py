"""`hvwatch eval-predict` end to end: on an NGSIM file written here, and on a short SUMO run."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import models.eval_predict as ep
from services.cli import main


def write_ngsim(path: Path) -> Path:
    """Three vehicles at 60 ft/s in two lanes, frames 10..119 (NGSIM columns, feet, 10 Hz)."""
    lines = []
    for vid, local_x_ft, y0_ft in ((1, 6.0, 100.0), (2, 18.0, 120.0), (3, 6.0, 40.0)):
        for f in range(10, 120):
            y = y0_ft + 6.0 * f
            lines.append(
                f"{vid} {f} 110 {1_118_846_980_000 + 100 * f} {local_x_ft} {y} 6000000 2000000 "
                f"15 6 2 60 0 {1 + int(local_x_ft // 12)} 0 0 0 0"
            )
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture()
def reports_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    out = tmp_path / "reports"
    monkeypatch.setattr(ep, "REPORTS_DIR", out)
    # learnt models: skipped, never faked
    monkeypatch.setenv("HVWATCH_ARTIFACTS_DIR", str(tmp_path / "no-artifacts"))
    return out


def test_ngsim_cv_is_exact_and_learnt_are_skipped(tmp_path: Path, reports_dir: Path, capsys) -> None:
    path = write_ngsim(tmp_path / "trajectories.txt")
    out = tmp_path / "pred.json"
    assert main(["eval-predict", "--ngsim", str(path), "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert set(result) == {"cv"}, "missing artifacts must be skipped, not estimated"
    assert result["cv"]["n_samples"] == 9
    assert max(result["cv"]["rmse_m"]) < 1e-3 and result["cv"]["fde_m"] < 1e-3  # constant-velocity traffic
    err = capsys.readouterr().err
    assert "skipping meatp" in err and "no artifact" in err
    # the report goes beside --json: an evaluation written elsewhere leaves the shipped report alone
    md = (tmp_path / "prediction-ngsim.md").read_text()
    assert "theirs NGSIM" in md and "0.51 | 0.76 | 0.85 | 1.05 | 1.36" in md and "ours NGSIM" in md
    assert not reports_dir.exists()
    assert main(["eval-predict", "--ngsim", str(path)]) == 0  # no --json: the report is reports/'s
    assert (reports_dir / "prediction-ngsim.md").read_text() == md


def test_bad_ngsim_file_is_a_cli_error(tmp_path: Path, reports_dir: Path, capsys) -> None:
    bad = tmp_path / "bad.txt"
    bad.write_text("1 2 3\n")
    assert main(["eval-predict", "--ngsim", str(bad)]) == 2
    assert "18 columns" in capsys.readouterr().err


def test_report_keeps_one_section_per_noise_level(reports_dir: Path) -> None:
    m = {"rmse_m": [1.0, 2.0, 3.0, 4.0, 5.0], "ade_m": 2.0, "fde_m": 5.0, "n_samples": 10}
    ep.write_report("highway", "SUMO highway, noise level 0", {"cv": m}, "note")
    md = ep.write_report("highway", "SUMO highway, noise level 2", {"cv": m}, "note").read_text()
    assert "## SUMO highway, noise level 0" in md and "## SUMO highway, noise level 2" in md
    assert "| Constant velocity | ours SUMO highway, noise level 2 | 1.00 | 2.00 | 3.00 | 4.00 | 5.00 |" in md


def test_json_output_beside_the_report_does_not_pollute_it(reports_dir: Path) -> None:
    """The README writes `--json reports/prediction-highway.json`: the report's own store is another file."""
    m = {"rmse_m": [1.0, 2.0, 3.0, 4.0, 5.0], "ade_m": 2.0, "fde_m": 5.0, "n_samples": 10}
    reports_dir.mkdir(parents=True, exist_ok=True)
    (reports_dir / "prediction-highway.json").write_text('{"cv": {"ade_m": 9.0}}')
    md = ep.write_report("highway", "SUMO highway, noise level 0", {"cv": m}, "note").read_text()
    assert [line for line in md.splitlines() if line.startswith("## ")] == ["## SUMO highway, noise level 0"]


@pytest.mark.slow
def test_eval_predict_on_a_short_simulation(tmp_path: Path, reports_dir: Path) -> None:
    from loadtest.scenarios import builtin_world
    from loadtest.simulate import simulate

    data = tmp_path / "run"
    simulate(builtin_world("highway"), 1.5, 3, data, progress=False)
    out = tmp_path / "pred.json"
    assert (
        main(
            ["eval-predict", "--scenario", "highway", "--data", str(data), "--noise", "1", "--json", str(out)]
        )
        == 0
    )
    cv = json.loads(out.read_text())["cv"]
    assert cv["n_samples"] > 50
    rmse = np.array(cv["rmse_m"])
    assert (np.diff(rmse) > 0).all() and 0.05 < rmse[0] < 5.0, rmse  # error grows with the horizon
    # another run's figures go beside --json: the shipped report (the standard run's) is not replaced
    assert not (reports_dir / "prediction-highway.md").exists()
    assert (tmp_path / "prediction-highway.md").is_file()


def test_a_damaged_graph_is_one_line_naming_it(tmp_path: Path, reports_dir: Path, monkeypatch,
                                               capsys) -> None:
    """A truncated or non-ONNX graph in the models folder was onnxruntime's InvalidProtobuf traceback."""
    models = tmp_path / "models"
    models.mkdir()
    for name in ("cslstm", "meatp-noshare", "meatp"):
        (models / f"highway-{name}.onnx").write_bytes(b"not an onnx graph")
    monkeypatch.setenv("HVWATCH_ARTIFACTS_DIR", str(models))
    out = tmp_path / "pred.json"
    out.write_text('{"kept": true}\n')
    path = write_ngsim(tmp_path / "trajectories.txt")
    assert main(["eval-predict", "--ngsim", str(path), "--json", str(out)]) == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    bad = models / "highway-cslstm.onnx"
    assert last.startswith(f"hvwatch eval-predict: error: {bad}: not a loadable ONNX graph"), last
    assert out.read_text() == '{"kept": true}\n' and not reports_dir.exists()
