"""ONNX export: parity with torch at batches 1, 7, 64, dynamic batch, h1 graph, encoders computed once,
weights read back from a graph and re-export."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from models.cslstm import CSLSTM, CSLSTMConfig
from models.export import (
    artifact_paths,
    export_onnx,
    export_predictor,
    onnx_session,
    parity,
    random_inputs,
    reexport,
    sha256_file,
    weights_from_onnx,
)
from models.meatp import MEATP, MEATPConfig, MultiEncoderAttention
from models.train import save_checkpoint


def make(name: str) -> torch.nn.Module:
    """An untrained model whose zero-initialised output layer is given weights (so parity means something)."""
    torch.manual_seed(0)
    if name == "cslstm":
        model = CSLSTM(CSLSTMConfig(lane_width_m=3.5))
        torch.nn.init.normal_(model.op.weight, std=0.3)
    else:
        model = MEATP(MEATPConfig(share_nbr_encoders=name == "meatp"))
        torch.nn.init.normal_(model.head.weight, std=0.5)
    return model.eval()


@pytest.mark.slow
@pytest.mark.parametrize("name", ["meatp", "cslstm"])
def test_export_parity_and_files(tmp_path: Path, name: str) -> None:
    model = make(name)
    real_like = random_inputs(64, seed=11)
    report = export_predictor(model, tmp_path, "highway", name, real_inputs=real_like)
    paths = artifact_paths(tmp_path, "highway", name)
    for key in ("onnx", "h1"):
        entry = report["files"][paths[key].name]
        assert entry["sha256"] == sha256_file(paths[key])
        assert max(report["parity_max_abs"][paths[key].name].values()) < 1e-4
    # parity on fresh inputs, batches 1, 7 and 64, and an odd batch through the dynamic axis
    fresh = random_inputs(64, seed=12)
    assert parity(model, paths["onnx"], fresh, 25, batches=(1, 7, 64, 33)) < 1e-4
    assert parity(model, paths["h1"], fresh, 1, batches=(1, 7, 64)) < 1e-4
    # the h1 graph gives the first point of the full graph
    feed = dict(zip(("target_hist", "nbr_hist", "nbr_mask"), (a[:9] for a in fresh), strict=True))
    (full,) = onnx_session(paths["onnx"]).run(["pred"], feed)
    (first,) = onnx_session(paths["h1"]).run(["pred"], feed)
    assert full.shape == (9, 25, 5) and first.shape == (9, 1, 5)
    np.testing.assert_allclose(first[:, 0], full[:, 0], atol=1e-5)


@pytest.mark.slow
def test_separate_neighbour_encoders_export_too(tmp_path: Path) -> None:
    model = make("meatp-separate")
    path = export_onnx(model, 1, tmp_path / "sep.h1.onnx")
    assert parity(model, path, random_inputs(64, seed=13), 1) < 1e-4


def test_graph_inputs_outputs_and_dynamic_batch(tmp_path: Path) -> None:
    path = export_onnx(make("meatp"), 1, tmp_path / "m.h1.onnx")
    graph = onnx.load(str(path)).graph
    assert [i.name for i in graph.input] == ["target_hist", "nbr_hist", "nbr_mask"]
    assert [o.name for o in graph.output] == ["pred"]
    for value in (*graph.input, *graph.output):
        assert value.type.tensor_type.elem_type == onnx.TensorProto.FLOAT
        assert value.type.tensor_type.shape.dim[0].dim_param == "batch"
    dims = [[d.dim_value or d.dim_param for d in i.type.tensor_type.shape.dim[1:]] for i in graph.input]
    assert dims == [[16, 2], [8, 16, 2], [8]]
    path = export_onnx(make("cslstm"), 1, tmp_path / "c.h1.onnx")
    graph = onnx.load(str(path)).graph
    dims = [[d.dim_value or d.dim_param for d in i.type.tensor_type.shape.dim[1:]] for i in graph.input]
    assert dims == [[16, 2], [8, 16, 2], [8]]


@pytest.mark.slow
def test_encoders_and_their_keys_values_are_computed_once(tmp_path: Path, monkeypatch) -> None:
    calls = {"n": 0}
    original = MultiEncoderAttention.keys_values

    def counting(self, *a, **k):
        calls["n"] += 1
        return original(self, *a, **k)

    monkeypatch.setattr(MultiEncoderAttention, "keys_values", counting)
    model = make("meatp")
    with torch.no_grad():
        model.decode(*(torch.from_numpy(a) for a in random_inputs(2)), 25)
    assert calls["n"] == model.cfg.n_dec_layers  # once per decoder layer, not per decoding step
    # in the graphs: 2 encoder softmaxes (target, neighbours), then 3 per step (self, target, neighbours)
    for horizon in (1, 25):
        path = export_onnx(model, horizon, tmp_path / f"m{horizon}.onnx")
        n_softmax = sum(node.op_type == "Softmax" for node in onnx.load(str(path)).graph.node)
        assert n_softmax == 2 + 3 * horizon - 1


@pytest.mark.slow
def test_meatp_graph_encodes_the_present_neighbours_only(tmp_path: Path) -> None:
    """Shared neighbour encoders: a NonZero of the mask picks the neighbours to encode, so no slot
    pattern (none present, all present, gaps) changes the numbers."""
    model = make("meatp")
    t, n, m = random_inputs(16, seed=21)
    m[:4] = 0.0
    m[4:8] = 1.0
    m[8:, ::2] = 0.0
    for horizon in (1, 25):
        path = export_onnx(model, horizon, tmp_path / f"s{horizon}.onnx")
        assert sum(node.op_type == "NonZero" for node in onnx.load(str(path)).graph.node) == 1
        for rows in (slice(0, 4), slice(0, 16), slice(4, 5)):
            assert parity(model, path, (t[rows], n[rows], m[rows]), horizon, (len(t[rows]),)) < 1e-4


@pytest.mark.parametrize("name", ["meatp", "meatp-separate", "cslstm"])
def test_weights_are_read_back_from_the_graph(tmp_path: Path, name: str) -> None:
    model = make(name)
    for p in model.parameters():  # every parameter distinct, none left at its initial value
        torch.nn.init.normal_(p, std=0.2)
    path = export_onnx(model, 25, tmp_path / "m.onnx")
    state = weights_from_onnx(path, model)
    assert set(state) == {n for n, _ in model.named_parameters()}
    for n, p in model.named_parameters():
        assert torch.equal(state[n], p.detach()), n
    # the wrong model for the graph: the names it lacks are named
    other = make("meatp" if name == "cslstm" else "cslstm")
    with pytest.raises(ValueError, match="no weights found"):
        weights_from_onnx(export_onnx(other, 1, tmp_path / "c.onnx"), model)


def test_the_shipped_cslstm_weights_reproduce_its_graphs() -> None:
    """`hvwatch export --source onnx` needs them: the shipped CS-LSTMs have no checkpoint here."""
    import json

    from services.paths import ARTIFACTS_DIR

    t, n, m = random_inputs(64, seed=5)
    for scenario in ("highway", "urban"):
        paths = artifact_paths(ARTIFACTS_DIR, scenario, "cslstm")
        model = CSLSTM(CSLSTMConfig(**json.loads(paths["card"].read_text())["config"])).eval()
        model.load_state_dict(weights_from_onnx(paths["onnx"], model))
        assert parity(model, paths["onnx"], (t, n, m), 25, (64,)) < 1e-4
        assert parity(model, paths["h1"], (t, n, m), 1, (64,)) < 1e-4


@pytest.mark.slow
def test_reexport_from_the_shipped_graph_keeps_its_predictions(tmp_path: Path) -> None:
    import json

    model = make("meatp")
    for p in model.parameters():  # as trained weights: no two parameters equal
        torch.nn.init.normal_(p, std=0.2)
    export_predictor(model, tmp_path, "highway", "meatp")
    paths = artifact_paths(tmp_path, "highway", "meatp")
    paths["card"].write_text(json.dumps({"config": model.cfg.to_dict(), "test": {"ade_m": 1.0}}))
    feed = dict(zip(("target_hist", "nbr_hist", "nbr_mask"), random_inputs(20, seed=4), strict=True))
    (before,) = onnx_session(paths["onnx"]).run(["pred"], feed)
    card = reexport("highway", "meatp", tmp_path, source="onnx", ckpt_dir=tmp_path, log=lambda _m: None)
    (after,) = onnx_session(paths["onnx"]).run(["pred"], feed)
    np.testing.assert_allclose(after, before, atol=1e-6)
    on_disk = json.loads(paths["card"].read_text())
    assert on_disk == json.loads(json.dumps(card)) and on_disk["test"] == {"ade_m": 1.0}
    for key in ("onnx", "h1"):
        assert on_disk["onnx"][paths[key].name]["sha256"] == sha256_file(paths[key])
    assert on_disk["exported"]["weights_from"].startswith("highway-meatp.onnx sha256 ")
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in paths.values())
    with pytest.raises(ValueError, match="source"):
        reexport("highway", "meatp", tmp_path, source="nowhere", ckpt_dir=tmp_path)
    # a checkpoint of another training (or of one still running) beside the graphs: `checkpoint`
    # refuses it, `auto` says so and reads the weights from the shipped graph instead
    other = make("meatp")
    save_checkpoint(tmp_path / "ckpt" / "highway-meatp.ckpt.pt",
                    {"model": other.state_dict(), "state": {"best_state": None}})
    with pytest.raises(ValueError, match="differ from the shipped graphs"):
        reexport("highway", "meatp", tmp_path, source="checkpoint", ckpt_dir=tmp_path / "ckpt",
                 log=lambda _m: None)
    said: list[str] = []
    card = reexport("highway", "meatp", tmp_path, source="auto", ckpt_dir=tmp_path / "ckpt", log=said.append)
    assert card["exported"]["weights_from"].startswith("highway-meatp.onnx sha256 ")
    assert any("is not the shipped graphs' training" in m for m in said)
    (again,) = onnx_session(paths["onnx"]).run(["pred"], feed)
    np.testing.assert_allclose(again, before, atol=1e-6)


@pytest.mark.slow
def test_export_command_and_its_errors(tmp_path: Path, capsys) -> None:
    import json

    from services.cli import main

    model = make("meatp")
    for p in model.parameters():
        torch.nn.init.normal_(p, std=0.2)
    export_predictor(model, tmp_path, "urban", "meatp")
    card = artifact_paths(tmp_path, "urban", "meatp")["card"]
    card.write_text(json.dumps({"config": model.cfg.to_dict()}))
    # (--source onnx: a checkpoint of a real training may be in .cache/train, which `auto` would try first)
    assert main(["export", "--scenario", "urban", "--model", "meatp", "--out", str(tmp_path),
                 "--source", "onnx"]) == 0
    assert "exported" in json.loads(card.read_text())
    assert main(["export", "--scenario", "urban", "--model", "meatp", "--out", str(tmp_path),
                 "--data", str(tmp_path / "nowhere")]) == 2
    assert "--data" in capsys.readouterr().err
    assert main(["export", "--scenario", "highway", "--model", "meatp", "--out", str(tmp_path)]) == 2
    assert "--out: " in capsys.readouterr().err  # the folder without the card is named, not --model



@pytest.mark.slow
def test_meatp_full_graph_is_float64_and_matches_torch_to_the_output_rounding(tmp_path: Path) -> None:
    """With trained weights (the shipped highway MEATP's, read back from its graph) a float32 5 s
    decoding is up to millimetres from the float64 one, so the 25-point graph computes in float64
    and matches torch in float64 to the final float32 rounding. The first-point graph stays float32
    (one step: no drift)."""
    from models.export import DecodeGraph, onnx_compute_dtype
    from services.paths import ARTIFACTS_DIR

    model = make("meatp")
    model.load_state_dict(weights_from_onnx(ARTIFACTS_DIR / "highway-meatp.onnx", model), strict=False)
    inputs = random_inputs(64, seed=31)
    full, first = export_onnx(model, 25, tmp_path / "m.onnx"), export_onnx(model, 1, tmp_path / "m.h1.onnx")
    assert (onnx_compute_dtype(full), onnx_compute_dtype(first)) == (torch.float64, torch.float32)
    assert DecodeGraph(model, 25).dtype == torch.float64 and DecodeGraph(model, 1).dtype == torch.float32
    assert parity(model, full, inputs, 25) < 2e-6
    assert parity(model, first, inputs, 1) < 2e-6
    # the float32 inputs and output are the contract either way
    graph = onnx.load(str(full)).graph
    kinds = [v.type.tensor_type.elem_type for v in (*graph.input, *graph.output)]
    assert kinds == [onnx.TensorProto.FLOAT] * 4


def test_shipped_artifacts_stay_under_5_mb() -> None:
    from services.paths import ARTIFACTS_DIR

    total = sum(p.stat().st_size for p in ARTIFACTS_DIR.iterdir() if p.is_file())
    assert total < 5_000_000, f"models/artifacts holds {total / 1e6:.2f} MB"


@pytest.mark.parametrize("meta", ['{"scenario": "highway"}', '{"scenario": '])
def test_export_refuses_a_run_of_the_other_scenario(tmp_path: Path, meta: str, capsys) -> None:
    """`--scenario urban --data <a highway run>` measured the urban predictor's parity on highway windows
    and recorded them in its card. Refused from meta.json alone, before any graph is read; a damaged
    meta.json is one line too."""
    from services.cli import main

    run = tmp_path / "run"
    run.mkdir()
    (run / "meta.json").write_text(meta)
    out = tmp_path / "artifacts"
    out.mkdir()
    assert main(["export", "--scenario", "urban", "--model", "meatp", "--out", str(out),
                 "--data", str(run)]) == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    expected = ("is a highway run, not --scenario urban" if "highway" in meta
                else "meta.json is not readable JSON")
    assert last.startswith(f"hvwatch export: error: --data: {run}") and expected in last, last
    assert list(out.iterdir()) == []
