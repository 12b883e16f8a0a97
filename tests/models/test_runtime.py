"""The runtime predictors: ONNX through onnxruntime without torch, cv dispatch, checks, chunking."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from models.cv import ConstantVelocity
from models.export import export_predictor, random_inputs
from models.meatp import MEATP, MEATPConfig
from models.runtime import load_predictor
from services.paths import REPO_ROOT

pytestmark = pytest.mark.slow  # the module fixture exports a graph (seconds)


@pytest.fixture(scope="module")
def models_dir(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, MEATP]:
    out = tmp_path_factory.mktemp("artifacts")
    torch.manual_seed(0)
    model = MEATP(MEATPConfig()).eval()
    torch.nn.init.normal_(model.head.weight, std=0.5)  # it starts at zero (constant velocity)
    report = export_predictor(model, out, "highway", "meatp")
    (out / "highway-meatp.card.json").write_text(json.dumps({"onnx": report["files"]}))
    return out, model


def test_learnt_predictor_matches_torch_and_picks_the_graph(models_dir) -> None:
    out, model = models_dir
    t, n, m = random_inputs(40, seed=3)
    with torch.no_grad():
        want = model.decode(torch.from_numpy(t), torch.from_numpy(n), torch.from_numpy(m)).numpy()
    full = load_predictor("highway", "meatp", 25, directory=out, threads=1)
    h1 = load_predictor("highway", "meatp", 1, directory=out, threads=1)
    h5 = load_predictor("highway", "meatp", 5, directory=out, threads=1)
    assert h1.path.name == "highway-meatp.h1.onnx" and full.path.name == "highway-meatp.onnx"
    np.testing.assert_allclose(full.predict(t, n, m), want, atol=1e-4)
    np.testing.assert_allclose(h1.predict(t, n, m), want[:, :1], atol=1e-4)
    np.testing.assert_allclose(h5.predict(t, n, m), want[:, :5], atol=1e-4)
    # chunked batches give the same numbers as one big batch
    chunked = load_predictor("highway", "meatp", 25, directory=out, threads=1, chunk_targets=7)
    np.testing.assert_allclose(chunked.predict(t, n, m), full.predict(t, n, m), atol=1e-6)
    # the graph encodes the present neighbours only: any pattern of empty slots, no neighbour at all
    m_sparse = m.copy()
    m_sparse[::3, 2:] = 0.0
    m_sparse[1::3, 5:] = 0.0
    m_sparse[5] = 0.0
    with torch.no_grad():
        want_sparse = model.decode(*(torch.from_numpy(a) for a in (t, n, m_sparse))).numpy()
    np.testing.assert_allclose(chunked.predict(t, n, m_sparse), want_sparse, atol=1e-4)
    np.testing.assert_allclose(h1.predict(t, n, m_sparse), want_sparse[:, :1], atol=1e-4)
    # a chunk without any neighbour, and garbage (NaN) in the empty slots, which never reach the output
    none = np.zeros_like(m[:9])
    n_nan = np.where(m_sparse[..., None, None] > 0.5, n, np.nan).astype(np.float32)
    with torch.no_grad():
        want_none = model.decode(*(torch.from_numpy(a) for a in (t[:9], n[:9], none))).numpy()
    np.testing.assert_allclose(chunked.predict(t[:9], n[:9], none), want_none, atol=1e-4)
    np.testing.assert_allclose(h1.predict(t, n_nan, m_sparse), want_sparse[:, :1], atol=1e-4)
    # float64 and non-contiguous inputs are accepted
    assert full.predict(t.astype(np.float64), n[:, :, :, :], m).shape == (40, 25, 5)


def test_parallel_sessions_give_the_same_numbers(models_dir) -> None:
    """threads = T runs the chunks on T single-threaded sessions at once: bit-identical output."""
    out, _model = models_dir
    t, n, m = random_inputs(300, seed=5)
    m[::2, 3:] = 0.0  # chunks with different numbers of neighbours present
    one = load_predictor("highway", "meatp", 1, directory=out, threads=1, chunk_targets=16)
    three = load_predictor("highway", "meatp", 1, directory=out, threads=3, chunk_targets=16)
    assert len(three.sessions) == 3 and len(one.sessions) == 1
    want = one.predict(t, n, m)
    np.testing.assert_array_equal(three.predict(t, n, m), want)
    np.testing.assert_array_equal(three.predict(t[:5], n[:5], m[:5]), one.predict(t[:5], n[:5], m[:5]))


def test_environment_overrides_the_artifacts_dir(models_dir, monkeypatch) -> None:
    out, _ = models_dir
    monkeypatch.setenv("HVWATCH_ARTIFACTS_DIR", str(out))
    assert load_predictor("highway", "meatp", 1).path.parent == out
    with pytest.raises(FileNotFoundError):
        load_predictor("urban", "meatp", 1)


def test_sha256_check_against_the_card(models_dir, tmp_path: Path) -> None:
    out, _ = models_dir
    load_predictor("highway", "meatp", 1, directory=out, verify_sha256=True)
    for f in out.iterdir():
        (tmp_path / f.name).write_bytes(f.read_bytes())
    tampered = tmp_path / "highway-meatp.h1.onnx"
    tampered.write_bytes(tampered.read_bytes() + b"\0")
    with pytest.raises(ValueError, match="sha256"):
        load_predictor("highway", "meatp", 1, directory=tmp_path, verify_sha256=True)


def test_cv_dispatch_and_input_errors(models_dir) -> None:
    t, n, m = random_inputs(6)
    cv = load_predictor("highway", "cv", 25)
    np.testing.assert_allclose(cv.predict(t, n, m), ConstantVelocity(25).predict(t), atol=1e-6)
    assert load_predictor("urban", "cv", 1).predict(t, n, m).shape == (6, 1, 5)
    learnt = load_predictor("highway", "meatp", 1, directory=models_dir[0], threads=1)
    with pytest.raises(ValueError, match="target_hist"):
        learnt.predict(t[:, :10], n, m)
    with pytest.raises(ValueError, match="nbr_hist"):
        learnt.predict(t, n[:, :4], m)
    with pytest.raises(ValueError, match="nbr_mask"):
        learnt.predict(t, n, m[:3])
    with pytest.raises(ValueError, match="horizon_points"):
        load_predictor("highway", "meatp", 26)
    with pytest.raises(ValueError, match="predictor"):
        load_predictor("highway", "lstm", 1)


def test_runtime_never_imports_torch(models_dir) -> None:
    out, _ = models_dir
    code = (
        "import sys\n"
        "import numpy as np\n"
        "from models.runtime import load_predictor\n"
        "p = load_predictor('highway', 'meatp', 1, threads=1)\n"
        "pred = p.predict(np.zeros((2, 16, 2)), np.zeros((2, 8, 16, 2)), np.zeros((2, 8)))\n"
        "assert pred.shape == (2, 1, 5)\n"
        "load_predictor('highway', 'cv', 25).predict(np.zeros((2, 16, 2)), np.zeros((2, 8, 16, 2)), "
        "np.zeros((2, 8)))\n"
        "assert 'torch' not in sys.modules, 'models.runtime imported torch'\n"
        "print('ok')\n"
    )
    env = {**os.environ, "HVWATCH_ARTIFACTS_DIR": str(out)}
    result = subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, env=env, capture_output=True,
                            text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "ok"


@pytest.mark.slow
def test_bench_infer_reports_every_figure(models_dir, tmp_path: Path, monkeypatch) -> None:
    """The benchmark command runs end to end on an exported graph (its figures are not asserted)."""
    import models.bench_infer as bi
    from services.cli import main

    out, _ = models_dir
    monkeypatch.setenv("HVWATCH_ARTIFACTS_DIR", str(out))
    monkeypatch.setattr(bi, "BATCHES", (1, 64))
    monkeypatch.setattr(bi, "CHUNKS", (64,))
    monkeypatch.setattr(bi, "bench_inputs", lambda scenario, n: (random_inputs(n), "random"))
    report = tmp_path / "bench.json"
    assert main(["bench-infer", "--scenario", "highway", "--json", str(report), "--seconds", "0.05"]) == 0
    result = json.loads(report.read_text())
    for label in ("h1", "full"):
        assert set(result["onnxruntime"][label]) == {"1", "64"}
        assert result["torch_eager_per_target"][label] > 0
        assert result["ratio_vs_torch_eager"][label] > 0
        rounds = result["ratio_rounds"][label]
        assert len(rounds) == bi.RATIO_ROUNDS
        ratios = sorted(r["ratio"] for r in rounds)
        assert result["ratio_vs_torch_eager"][label] == ratios[len(ratios) // 2]  # the median round
    assert result["paper_ms_per_target_step"] == 4.8
    assert result["reference_work_ms"]["start"] > 0 and result["reference_work_ms"]["end"] > 0
    assert set(result["goals"]) == {"onnxruntime_vs_torch_eager_at_least_100x",
                                    "h1_at_least_30000_target_steps_per_s"}
    assert main(["bench-infer", "--scenario", "urban", "--seconds", "0.05"]) == 2  # no urban graph there


def test_a_damaged_graph_is_a_model_file_error_naming_it(models_dir, tmp_path: Path) -> None:
    """onnxruntime's own errors (InvalidProtobuf, ...) derive from Exception only: each command that
    loads a graph showed them as a traceback."""
    from models.runtime import ModelFileError

    out, _ = models_dir
    bad = tmp_path / "highway-meatp.h1.onnx"
    bad.write_bytes((out / "highway-meatp.h1.onnx").read_bytes()[:1000])
    with pytest.raises(ModelFileError) as info:
        load_predictor("highway", "meatp", horizon_points=1, directory=tmp_path)
    assert str(info.value).startswith(f"{bad}: not a loadable ONNX graph")
